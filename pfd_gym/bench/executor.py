"""Where the benchmark's jobs run: this process, spawned worker processes, or Ray tasks.

A :class:`Job` is one shard's work (``record``, ``fit`` or ``score``, see
`pfd_gym.bench.jobs`) and the file it writes; the :class:`Executor` runs the
jobs whose file is missing, so a stage that is run again skips what is done.
Where a job runs never changes what it writes.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from .jobs import init_worker, run_job, summary_path


@dataclass
class Job:
    """One shard's work: ``kind`` (record, fit, score) with ``params``, writing the file ``rel`` under the root."""

    kind: str
    params: dict
    rel: str  # output path relative to the root
    units: int = 1  # rollouts, for the progress bar

    def spec(self, root: Path) -> dict:
        return {"kind": self.kind, "params": {**self.params, "root": str(root)}, "out": str(root / self.rel)}


class PartPending(RuntimeError):
    """This process did its part of a stage; other parts (other machines) have not finished theirs yet."""


def in_part(rel: str, part: tuple[int, int] | None) -> bool:
    """Whether the job with output ``rel`` belongs to part ``i`` of ``n`` (a stable hash of its name)."""
    if part is None:
        return True
    i, n = part
    return int(hashlib.sha1(rel.encode()).hexdigest(), 16) % n == i


def _parent_running(parent: int) -> bool:
    """Whether ``parent`` is still this process's parent and has not exited.

    A killed parent that nobody reaps (its own parent killed too, under an
    init that does not reap) stays a zombie, and the child's ``getppid()``
    still names it: on Linux its state in /proc says it exited.
    """
    if os.getppid() != parent:
        return False
    try:
        with open(f"/proc/{parent}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:  # no /proc (not Linux): getppid() is all there is
        return True


def _init_pool_worker(parent: int, poll_seconds: float = 2.0) -> None:
    """A worker process's set-up, and a watchdog: it exits once its parent is gone.

    A pool's workers outlive a parent that is killed (SIGTERM, SIGKILL, the
    end of a working session) and would go on computing jobs nobody collects.
    """
    import threading
    import time

    init_worker()

    def watch():
        while _parent_running(parent):
            time.sleep(poll_seconds)
        os._exit(1)

    threading.Thread(target=watch, name="pfd-bench-parent-watch", daemon=True).start()


#: where jobs run: this process or spawned worker processes ("processes"), or Ray tasks ("ray")
BACKENDS = ("processes", "ray")


class Executor:
    """Runs jobs in this process (``workers=1``) or in spawned worker processes; skips finished ones.

    With ``part=(i, n)`` it runs only the jobs of part i of n and raises
    :class:`PartPending` while jobs of other parts are missing: n machines
    sharing the output directory each rerun ``--part i/n`` until it exits
    cleanly.

    ``backend="ray"`` submits every job as a Ray task (one CPU each) instead:
    to the cluster at ``ray_address`` (or ``RAY_ADDRESS``), else to a local Ray
    with ``workers`` CPUs. A job writes its own file under ``root``, so on a
    cluster ``root`` must be a directory every node sees (a shared
    filesystem). The numbers do not depend on where a job ran.
    """

    def __init__(self, root: Path, workers: int = 1, progress: bool = True, part: tuple[int, int] | None = None,
                 backend: str = "processes", ray_address: str | None = None):
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
        self.root = Path(root)
        self.workers = int(workers)
        self.progress = progress
        self.part = part
        self.backend = backend
        self.ray_address = ray_address
        self._ray_task = None
        self.computed: dict[str, list[str]] = defaultdict(list)
        self.seconds: dict[str, float] = defaultdict(float)
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def done(self, job: Job) -> bool:
        out = self.root / job.rel
        return out.exists() and (job.kind != "record" or summary_path(out).exists())

    def run(self, jobs: list[Job], desc: str) -> None:
        todo, seen = [], set()
        for job in jobs:
            if job.rel not in seen and not self.done(job):
                todo.append(job)
                seen.add(job.rel)
        if not todo:
            return
        mine = [j for j in todo if in_part(j.rel, self.part)]
        self._run(mine, desc)
        missing = [j for j in todo if not self.done(j)]
        if missing:
            raise PartPending(f"{desc}: {len(missing)} job(s) of other parts are not finished yet")

    def _run(self, todo: list[Job], desc: str) -> None:
        from tqdm import tqdm

        if not todo:
            return
        bar = tqdm(total=sum(j.units for j in todo), desc=desc, unit="rollout", disable=not self.progress,
                   dynamic_ncols=True, leave=True, miniters=1, mininterval=0.5)
        try:
            if self.backend == "ray":
                self._run_ray(todo, bar)
            elif self.workers <= 1:
                for job in todo:
                    self._finish(job, run_job(job.spec(self.root)), bar)
            else:
                if self._pool is None:
                    self._pool = ProcessPoolExecutor(
                        max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                        initializer=_init_pool_worker, initargs=(os.getpid(),),
                    )
                futures = {self._pool.submit(run_job, job.spec(self.root)): job for job in todo}
                try:
                    for future in as_completed(futures):
                        self._finish(futures[future], future.result(), bar)  # re-raises a job's error
                finally:
                    for future in futures:
                        future.cancel()  # after an error or Ctrl-C: drop what has not started
        finally:
            bar.close()

    def _run_ray(self, todo: list[Job], bar) -> None:
        try:
            import ray
        except ImportError:
            raise ImportError("backend 'ray' needs Ray: pip install 'pfd-gym[ray]' (or pip install ray)") from None
        if self._ray_task is None:
            if not ray.is_initialized():
                address = self.ray_address or os.environ.get("RAY_ADDRESS")
                local = {} if address else {"num_cpus": self.workers}
                # Ray's workers import pfd_gym from their own Python: every node needs pfd-gym installed
                ray.init(address=address, include_dashboard=False, log_to_driver=False,
                         runtime_env={"env_vars": {"HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}},
                         **local)
            self._ray_task = ray.remote(num_cpus=1, max_retries=0)(run_job)
        refs = {self._ray_task.remote(job.spec(self.root)): job for job in todo}
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    self._finish(refs[ref], ray.get(ref), bar)  # re-raises a job's error
        finally:
            for ref in pending:
                ray.cancel(ref)

    def _finish(self, job: Job, info: dict, bar) -> None:
        self.computed[job.kind].append(job.rel)
        self.seconds[job.kind] += info.get("seconds", 0.0)
        bar.update(job.units)
