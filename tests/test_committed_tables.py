"""Committed tables regenerate from the committed logs: results/at_failure's grid-world cell and Ant study tables,
written again into a temporary file by the command their README gives, equal the committed ones; so do the
tools/report.py tables of results/table1/ and results/ant_first/."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("table", ["grid_cell", "ant_study"])
def test_a_committed_table_regenerates_from_the_committed_logs(tmp_path, table):
    out = tmp_path / f"{table}.md"
    script = ROOT / "results" / "at_failure" / f"{table}.py"
    proc = subprocess.run([sys.executable, str(script), str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert out.read_text() == (ROOT / "results" / "at_failure" / f"{table}.md").read_text()


@pytest.mark.parametrize("study", ["table1", "ant_first"])
def test_a_studys_report_tables_regenerate_from_its_runs(tmp_path, study):
    """results/<study>/'s tables are tools/report.py's on results/<study>/runs/ (the command its README gives)."""
    folder = ROOT / "results" / study
    cmd = [sys.executable, str(ROOT / "tools" / "report.py"), "--runs-dir", str(folder / "runs"), "--no-figures"]
    proc = subprocess.run([*cmd, "--out-dir", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    written = sorted(p.name for p in tmp_path.iterdir())
    assert written == sorted(p.name for p in folder.iterdir() if p.suffix in (".md", ".csv") and p.name != "README.md")
    for name in written:
        assert (tmp_path / name).read_text() == (folder / name).read_text(), name


def _ant_study_module():
    spec = importlib.util.spec_from_file_location(
        "at_failure_ant_study", ROOT / "results" / "at_failure" / "ant_study.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_strict_regain_needs_two_successive_evals_at_the_threshold():
    regain = _ant_study_module().regain
    evals = [(200, 5.0), (400, 9.5), (600, 8.0), (800, 9.1), (1000, 9.0), (1200, 2.0)]
    assert regain(evals, 9.0) == 800  # 400 reaches it alone; 800 and 1000 both do
    assert regain(evals, 9.2) is None  # never twice in a row
    assert regain(evals[-1:], 1.0) is None  # one eval is not two


def test_the_reference_rule_and_the_aim_count_every_study_run_against_r(monkeypatch):
    """With made-up runs: R is the mean of the reference seeds' finals; a run regains to 0.9 R by the strict rule; the
    deliverable-4 rule takes the lower of 0.9 D0 and 0.9 R; the aim counts regains within 2000 episodes."""
    study = _ant_study_module()

    def run(final: float, reach: int, collapse: bool = False, d0: float = 10.0) -> dict:
        evals = [(e, final if e >= reach else 0.5) for e in range(200, 4001, 200)]
        return {"D0": d0, "final": final, "evals": evals, "collapse": collapse, "test": -200.0 if collapse else 10.0}

    references = {("A", 4): 4.0, ("A", 5): 6.0, ("A", 6): 5.0, ("B", 4): 8.0, ("B", 5): 8.0, ("B", 6): 8.0}
    runs = {}
    for proto in study.PROTOCOLS:
        for f in study.FAILURES:
            for m in study.METHODS:
                for s in study.SEEDS:
                    # empty memory, failure A: reaches 4.6 m (0.92 R, R = 5) at 1800 episodes, or at 2600 for seed 8;
                    # failure B: reaches 7.0 m (< 0.9 R = 7.2, > 0.9 D0 = 6.3 with D0 = 7), one CA-MQF collapse
                    if proto == "empty" and f == "A":
                        runs[(proto, f, m, s)] = run(4.6, 2600 if s == 8 else 1800)
                    elif proto == "empty":
                        runs[(proto, f, m, s)] = run(7.0, 600, collapse=(m == "ca-mqf" and s == 4), d0=7.0)
                    else:
                        runs[(proto, f, m, s)] = run(2.0, 200)
    text = "\n".join(study.reference_sections(runs, {key: run(final, 1000) for key, final in references.items()}))
    assert "- R of failure A: 5.00 m" in text and "- R of failure B: 8.00 m" in text
    assert "| A | 4 | 4.00 | 1000 | 10.0 |" in text  # the reference's own episodes to 90% of its final
    assert "| A | MQF | 8 | 0.40 / 0.92 | – / 2600 |" in text
    assert "| B | CA-MQF | 4 | 0.25 / 0.88 | – / – |" in text
    assert "regain (strict rule, to min(0.9 × D0, 0.9 × R), within 4000 episodes): 20/20" in text
    assert "- collapses: 1/20" in text and "(≥ 11 regain, ≤ 2 collapse): yes" in text
    assert "- empty memory, MQF: 4/10" in text and "0 of 10 collapse; the aim is not met" in text
    assert "- empty memory, CA-MQF: 4/10" in text and "1 of 10 collapse; the aim is not met" in text
    assert "- kept memory, MQF: 0/10" in text


def test_the_pooled_section_gives_each_protocol_and_methods_median_range_and_counts():
    """Made-up runs: the pooled row of a protocol and method takes only its finished runs; median [min–max] of the
    drop, the final distance and the peak |mean Q|; regains and collapses as k/n with Wilson intervals."""
    study = _ant_study_module()
    runs = {
        (p, f, m, s): None for p in study.PROTOCOLS for f in study.FAILURES for m in study.METHODS for s in study.SEEDS
    }
    finals = [3.0, 5.0, 9.0]
    for s, final in zip(study.SEEDS, finals, strict=False):
        run = {
            "drop": final / 2,
            "final": final,
            "peak |Q|": 100.0 * final,
            "collapse": s == 4,
            "regain": 1000 if s == 6 else None,
        }
        runs[("empty", "A", "mqf", s)] = run
    text = "\n".join(study.pooled_section(runs))
    assert "| empty | MQF | 3 | 2.50 [1.50–4.50] | 1/3 [0.06, 0.79] | 5.00 [3.00–9.00] | 1/3 [0.06, 0.79] |" in text
    assert "| 500 [300–900] |" in text
    assert "| kept | CA-MQF | 0 | pending |" in text


def test_the_held_out_choice_takes_the_higher_mean_final_distance_a_collapse_counting_zero(monkeypatch, tmp_path):
    """results/at_failure/heldout.py on made-up runs: 3e-4 ends farther on 3 of its 4 runs but collapses on the
    fourth (scored 0), so 1e-4, with the higher mean score, is chosen; the base is reported, never chosen."""
    monkeypatch.syspath_prepend(str(ROOT / "results" / "at_failure"))  # heldout.py imports ant_study
    spec = importlib.util.spec_from_file_location("at_failure_heldout", ROOT / "results" / "at_failure" / "heldout.py")
    heldout = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(heldout)
    finals = {"base": [9.0] * 4, "lr3e-4": [8.0, 8.0, 8.0, 8.5], "lr1e-4": [6.5] * 4}
    order = {}

    def made_up(path):
        remedy = next(r for r in finals if f"heldout-{r}-" in str(path))
        i = order[remedy] = order.get(remedy, -1) + 1
        collapse = remedy == "lr3e-4" and i == 3
        return {
            "D0": 10.0,
            "drop": 5.0,
            "regain": None,
            "final": finals[remedy][i],
            "collapse": collapse,
            "peak |Q|": 1,
        }

    monkeypatch.setattr(heldout, "measures", made_up)
    monkeypatch.setattr(sys, "argv", ["heldout.py", str(tmp_path / "h.md")])
    heldout.main()
    text = (tmp_path / "h.md").read_text()
    assert "- Adam at 3e-4: mean score 6.00 m over 4 runs" in text
    assert "- Adam at 1e-4: mean score 6.50 m over 4 runs" in text
    assert "- base (empty memory, new Adam at 1e-3): mean score 9.00 m over 4 runs" in text
    assert "Chosen: Adam at 1e-4." in text


def test_the_ant_study_figure_draws_from_the_committed_logs(tmp_path):
    """results/at_failure/figure.py, the command docs/at_failure.md gives, writes a PNG of its 2 × 2 panels."""
    out = tmp_path / "fig.png"
    script = ROOT / "results" / "at_failure" / "figure.py"
    proc = subprocess.run([sys.executable, str(script), str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    head = out.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    assert (int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")) == (
        1100,
        715,
    )  # 10 × 6.5 in, 110 dpi
