"""pfd_gym.bench.compare: the policy-against-policy tables read the numbers of results.json as they are."""

from pathlib import Path

import pytest

from pfd_gym.bench import compare

FULL = Path(__file__).resolve().parents[2] / "docs" / "bench" / "full_results.json"


def _row(table: str, *starts: str) -> list[str]:
    rows = [line for line in table.splitlines() if all(s in line for s in starts)]
    assert len(rows) == 1, rows
    return [c.strip() for c in rows[0].strip("|").split("|")]


def test_policy_table_reads_pfd_intervals_sets_and_checkpoint_record():
    runs = compare.load_runs([FULL])
    table = compare.policy_table(runs)
    row = _row(table, "`smolvla_mw4`")
    # docs/benchmark.md "Reading the numbers": 0.423 [0.363, 0.484] under pos; 107 successes of 400 there
    assert row[:4] == ["`smolvla_mw4`", "1.21 M", "mw4: 4 tasks, 800 demos", "100"]
    assert row[4:7] == ["107 / 293", "0.423 [0.363, 0.484]", "0.448-0.559"]
    assert row[-1] == "0.457"  # (0.423 + 0.482 + 0.466) / 3
    assert _row(table, "`act_mw4`")[1] == "11.41 M"


def test_method_table_has_every_method_and_both_controls_per_policy():
    runs = compare.load_runs([FULL], policies=["smolvla_mw4"])
    table = compare.method_table(runs)
    for label in ("PFD", "Sampling", "ACE", "PCA-KMeans", "RND", "*length* (control)", "*null* (control)"):
        _row(table, "`smolvla_mw4`", f"| {label} |")
    assert "act_mw4" not in table
    assert _row(table, "| RND |")[2:5] == ["0.629 [0.570, 0.688]", "0.616 [0.563, 0.672]", "0.590 [0.536, 0.652]"]
    assert _row(table, "*length*")[2] == "0.500"


def test_unknown_policy_is_refused_with_what_the_files_hold():
    with pytest.raises(ValueError, match="no policy runs named smolvla_mw10"):
        compare.load_runs([FULL], policies=["smolvla_mw10"])


def test_cli_writes_the_markdown_and_the_figure(tmp_path, capsys):
    out, png = tmp_path / "table.md", tmp_path / "fig.png"
    compare.main([str(FULL), "--policies", "smolvla_mw4", "--out", str(out), "--plot", str(png)])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert out.read_text() in printed
    assert "0.423 [0.363, 0.484]" in out.read_text()
