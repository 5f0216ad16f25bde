"""Recordings that survive a crash: every finished episode in complete files, and the recovery of a crashed directory.

lerobot 0.6.1 keeps one Parquet writer open for the data rows and one for
``meta/episodes`` across a whole session and writes their footers only at
``finalize()``, so a process killed mid-session (SIGKILL, out of memory, power)
leaves files nobody can read and loses every episode of the session.
`DurableEpisodes` makes each finished episode durable as soon as lerobot has
saved it: it closes both writers (the footers are written) and starts the next
episode in new files, exactly as lerobot's own ``LeRobotDataset.resume`` does
for a new session (the writer's "latest episode" is forgotten and
``meta.episodes`` holds the episodes on disk). Then it writes a checkpoint,
``meta/pfd_gym_durable.json``, atomically: how many episodes are durable, and
lerobot's ``info.json``, ``stats.json`` and task list as they stood then.

`recover_dataset` turns the directory a crash left into the dataset of its
durable episodes: it checks each one's rows and files, deletes what the episode
in progress left (footerless files, staged images), restores ``info.json``,
``stats.json`` and the task list from the checkpoint, and truncates pfd-gym's
own per-episode records (`truncate_episode_records`). ``LeRobotDataset`` then
loads it, and ``LeRobotDataset.resume`` continues recording into it
(``pfd-collect --resume``, ``lerobot-rollout --resume=true --monitor ...``).

    pfd-recover-dataset outputs/rollout_mw      # what a crash left -> a dataset that loads
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from pfd_gym.files import write_atomic

logger = logging.getLogger(__name__)

CHECKPOINT = "meta/pfd_gym_durable.json"
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
#: pfd-gym's own JSON records next to a dataset that list its episodes ("episodes": [{"episode_index": ...}])
EPISODE_RECORDS = ("pfd_rollout.json", "meta/pfd_gym_collect.json")


class RecoveryError(RuntimeError):
    """A directory that cannot be turned into a dataset (the message says why and what to do)."""


def write_json_atomic(path: Path, data) -> None:
    """JSON that a crash leaves old or new, never torn; synced to the disk before the rename (a power cut too)."""
    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1)
            f.flush()
            os.fsync(f.fileno())

    write_atomic(path, write)


def _fsync_files(paths) -> None:
    for p in paths:
        try:
            fd = os.open(p, os.O_RDONLY)
        except OSError:
            continue
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class DurableEpisodes:
    """Make every episode a lerobot ``dataset`` saves durable the moment ``save_episode`` returns.

    Call `after_save` right after each ``dataset.save_episode()`` (pfd-collect
    and the lerobot-rollout plugin do). It costs tens of milliseconds per episode
    (median 46 ms over 40 episodes of pfd-collect on the 2 shared cores here, the
    same for the first and the last five) and one data file plus one
    ``meta/episodes`` file per episode (lerobot's readers take any number of files).
    """

    def __init__(self, dataset):
        if dataset.writer is None:
            raise ValueError("DurableEpisodes needs a dataset opened for recording (LeRobotDataset.create or .resume)")
        self.dataset = dataset
        self._rows = self._rows_on_disk(dataset.meta)
        self.checkpoint()  # a crash during the first episode leaves a checkpoint of the episodes before it

    @staticmethod
    def _rows_on_disk(meta) -> list[dict]:
        episodes = meta.episodes
        return [] if episodes is None else list(episodes.to_list())

    def after_save(self) -> None:
        import datasets

        writer, meta = self.dataset.writer, self.dataset.meta
        if meta.latest_episode is None:
            return  # nothing saved since the last call
        writer.close_writer()  # the data file's footer
        meta._close_writer()  # the buffered episode rows and the meta/episodes file's footer
        last = {k: v[0] if isinstance(v, list) else v for k, v in meta.latest_episode.items() if not k.startswith("stats/")}
        self._rows.append(last)
        # what LeRobotDataset.resume sets up: the next episode goes into new files after the ones on disk
        meta.episodes = datasets.Dataset.from_list(self._rows)
        meta.latest_episode = None
        writer._latest_episode = None
        self.checkpoint(self._episode_files(last))

    def _episode_files(self, row: dict) -> list[Path]:
        """The data, metadata and video files of the episode `row` describes (to sync before its checkpoint)."""
        from lerobot.datasets.utils import DEFAULT_EPISODES_PATH

        meta, root = self.dataset.meta, Path(self.dataset.meta.root)
        files = [root / meta.data_path.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]),
                 root / DEFAULT_EPISODES_PATH.format(chunk_index=row["meta/episodes/chunk_index"],
                                                     file_index=row["meta/episodes/file_index"])]
        for key in meta.video_keys:
            files.append(root / meta.video_path.format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                       file_index=row[f"videos/{key}/file_index"]))
        return files + [root / TASKS]

    def checkpoint(self, files: list[Path] = ()) -> None:
        """Write the checkpoint: the durable episodes' count and lerobot's metadata as it stood then (after
        syncing `files`, the last episode's, to the disk: the checkpoint never counts what a power cut can lose)."""
        meta = self.dataset.meta
        root = Path(meta.root)
        _fsync_files(files)
        write_json_atomic(root / CHECKPOINT, {
            "episodes": int(meta.total_episodes),
            "frames": int(meta.total_frames),
            "info": json.loads((root / INFO).read_text()),
            "stats": json.loads((root / STATS).read_text()) if (root / STATS).is_file() else None,
            "tasks": _task_list(meta.tasks),
        })


#: below this much free space a failure to save is reported as a full disk (lerobot's image writer logs
#: ENOSPC and goes on; the save then fails on an unreadable image)
FULL_DISK_BYTES = 1 << 20


def full_disk_error(root: Path, err: BaseException, what: str) -> OSError | None:
    """An ``OSError(ENOSPC)`` that says what happened and what to do, when saving `what` failed on a full disk."""
    cause, full = err, False
    while cause is not None and not full:
        full = isinstance(cause, OSError) and cause.errno == errno.ENOSPC
        cause = cause.__cause__ or cause.__context__
    try:
        full = full or shutil.disk_usage(root).free < FULL_DISK_BYTES
    except OSError:
        pass
    if not full:
        return None
    return OSError(errno.ENOSPC, f"no space left on the device of {root} while saving {what} ({err!r}); the "
                                 f"episodes saved before it are kept: free some space, then pfd-recover-dataset "
                                 f"{root} (or resume the recording, which recovers it first)")


def _task_list(tasks) -> list[str]:
    if tasks is None or len(tasks) == 0:
        return []
    return [str(t) for t in tasks.sort_values("task_index").index]


@dataclass
class Recovery:
    """What `recover_dataset` found and did."""

    root: Path
    episodes: int
    frames: int
    dropped_files: list[str] = field(default_factory=list)
    already_complete: bool = False

    def summary(self) -> str:
        if self.already_complete:
            return f"{self.root}: complete, {self.episodes} episodes, {self.frames} frames; nothing to recover"
        return (f"{self.root}: {self.episodes} finished episodes ({self.frames} frames) kept; "
                f"{len(self.dropped_files)} files of the episode in progress removed")


def _readable(path: Path):
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path)
    except Exception:  # footerless (the writer never closed it) or torn
        return None


def nothing_recorded(root: Path) -> bool:
    """Whether `root` is what a recording killed before its first checkpoint leaves: no episode, no checkpoint,
    and nothing but lerobot's metadata of an empty dataset (so that starting afresh loses nothing)."""
    root = Path(root)
    if (root / CHECKPOINT).is_file():
        return False
    try:
        info = json.loads((root / INFO).read_text()) if (root / INFO).is_file() else {"total_episodes": 0}
    except ValueError:
        info = {"total_episodes": 0}  # torn while lerobot created it
    files = [p for p in root.rglob("*") if p.is_file()]
    return info.get("total_episodes") == 0 and all(p.parent == root / "meta" for p in files)


def recover_dataset(root: str | Path) -> Recovery:
    """Turn the directory a crashed recording left into a dataset of its durable episodes (see the module doc)."""
    import pyarrow.compute as pc

    root = Path(root).expanduser()
    if not (root / INFO).is_file():
        raise RecoveryError(f"{root} holds no LeRobotDataset ({INFO} is missing)")
    checkpoint_path = root / CHECKPOINT
    if not checkpoint_path.is_file() and nothing_recorded(root):
        return Recovery(root, 0, 0, already_complete=True)  # killed before the recording began
    if not checkpoint_path.is_file():
        raise RecoveryError(
            f"{root} was not recorded with durable episodes ({CHECKPOINT} is missing): only recordings made by "
            f"pfd-collect or lerobot-rollout --monitor can be recovered"
        )
    ck = json.loads(checkpoint_path.read_text())
    n = int(ck["episodes"])
    info = ck["info"]
    dropped: list[str] = []

    # episode rows of the durable episodes, from readable meta/episodes files
    rows: dict[int, dict] = {}
    meta_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    keep_meta: set[Path] = set()
    for path in meta_files:
        table = _readable(path)
        if table is None:
            continue
        indices = table.column("episode_index").to_pylist()
        if indices and max(indices) < n:
            keep_meta.add(path)
            for row in table.select([c for c in table.column_names if not c.startswith("stats/")]).to_pylist():
                rows[int(row["episode_index"])] = row
        elif indices and min(indices) < n:
            raise RecoveryError(f"{path} mixes durable episodes with later ones; it was not written by DurableEpisodes")
    missing = [i for i in range(n) if i not in rows]
    if missing:
        raise RecoveryError(f"{root}: the checkpoint counts {n} durable episodes but the metadata of {missing} is "
                            f"unreadable; the directory was changed after the crash")

    # their data rows, each episode's rows complete, and their videos
    data_path, video_path = info["data_path"], info.get("video_path")
    video_keys = [k for k, ft in info["features"].items() if ft["dtype"] == "video"]
    keep_data: set[Path] = set()
    keep_videos: set[Path] = set()
    tables: dict[Path, object] = {}
    for i in range(n):
        row = rows[i]
        path = root / data_path.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        if path not in tables:
            tables[path] = _readable(path)
        table = tables[path]
        if table is None:
            raise RecoveryError(f"{root}: the data file {path.name} of durable episode {i} is unreadable")
        count = pc.sum(pc.equal(table.column("episode_index"), i)).as_py() or 0
        if count != row["length"]:
            raise RecoveryError(f"{root}: durable episode {i} has {count} data rows, its metadata {row['length']}")
        keep_data.add(path)
        for key in video_keys:
            vpath = root / video_path.format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                             file_index=row[f"videos/{key}/file_index"])
            if not vpath.is_file():
                raise RecoveryError(f"{root}: the video {vpath} of durable episode {i} is missing")
            keep_videos.add(vpath)
    for path in keep_data:
        idx = tables[path].column("episode_index")
        if pc.max(idx).as_py() >= n:
            raise RecoveryError(f"{path} mixes durable episodes with later ones; it was not written by DurableEpisodes")

    # what the episode in progress left
    for sub, keep in (("data", keep_data), ("meta/episodes", keep_meta), ("videos", keep_videos)):
        for path in sorted((root / sub).rglob("*")) if (root / sub).is_dir() else []:
            if path.is_file() and path not in keep:
                dropped.append(str(path.relative_to(root)))
                path.unlink()
    if (root / "images").is_dir():  # lerobot's staged frames of the episode in progress
        dropped.append("images/")
        shutil.rmtree(root / "images")
    for stray in root.rglob(".*.tmp"):  # write_atomic's temporary files
        stray.unlink()

    already = not dropped and json.loads((root / INFO).read_text()).get("total_episodes") == n
    _restore_metadata(root, ck)
    truncate_episode_records(root, n)
    frames = int(ck["frames"])
    rec = Recovery(root, n, frames, dropped, already_complete=already)
    logger.info("pfd-gym: %s", rec.summary())
    return rec


def _restore_metadata(root: Path, ck: dict) -> None:
    """info.json, stats.json and tasks.parquet as they stood when the last durable episode was saved."""
    import pandas as pd

    write_json_atomic(root / INFO, ck["info"])
    if ck.get("stats") is not None:
        write_json_atomic(root / STATS, ck["stats"])
    elif (root / STATS).is_file() and ck["episodes"] == 0:
        (root / STATS).unlink()
    tasks_path = root / TASKS
    if ck["tasks"]:
        current = _readable(tasks_path) if tasks_path.is_file() else None
        wanted = pd.DataFrame({"task_index": range(len(ck["tasks"]))}, index=pd.Index(ck["tasks"], name="task"))
        if current is None or current.num_rows != len(ck["tasks"]):
            write_atomic(tasks_path, wanted.to_parquet)
    elif tasks_path.is_file():
        tasks_path.unlink()


def truncate_episode_records(root: Path, n: int) -> None:
    """Keep only the first `n` episodes in pfd-gym's own JSON records next to the dataset."""
    for name in EPISODE_RECORDS:
        path = Path(root) / name
        if not path.is_file():
            continue
        try:
            record = json.loads(path.read_text())
        except json.JSONDecodeError:
            raise RecoveryError(f"{path} is torn (it is written atomically; was it edited?)") from None
        episodes = record.get("episodes")
        if isinstance(episodes, list):
            record["episodes"] = [e for e in episodes if int(e.get("episode_index", 0)) < n]
            write_json_atomic(path, record)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="pfd-recover-dataset",
        description="Turn the directory a crashed pfd-collect or lerobot-rollout --monitor left into a LeRobotDataset "
                    "holding every finished episode (then record more with pfd-collect --resume or "
                    "lerobot-rollout --resume=true)",
    )
    parser.add_argument("root", help="the dataset directory (--root / --dataset.root of the crashed run)")
    args = parser.parse_args(argv)
    try:
        rec = recover_dataset(args.root)
    except RecoveryError as e:
        parser.exit(2, f"pfd-recover-dataset: error: {e}\n")
    print(rec.summary())


if __name__ == "__main__":
    main()
