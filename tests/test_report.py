"""``python -m safe_metarl.report``: Table 3 from hand-written eval.json files, and figures."""

import json
import math
import re

import numpy as np
import pytest
from hydra import compose, initialize_config_module

from safe_metarl.evaluate import evaluate
from safe_metarl.report import main, report
from safe_metarl.report.collect import collect, group
from safe_metarl.report.tables import fmt


def _summary(task, algo, backbone, fuel, std, q, safe, cont, qp, comp=None, unit="m/s"):
    return {
        "task": task,
        "algo": algo,
        "backbone": backbone,
        "episodes": 500,
        "bank_seed": 2026,
        "fuel_mean": fuel,
        "fuel_std": std,
        "fuel_q1": q[0],
        "fuel_q2": q[1],
        "fuel_q3": q[2],
        "fuel_unit": unit,
        "safe_rate": safe,
        "safe_rate_continuous": cont,
        "qp_failure_rate": qp,
        "completion_rate": comp,
    }


def _run(root, algo, backbone, task, seed, summary):
    d = root / algo / backbone / task / f"seed{seed}"
    d.mkdir(parents=True)
    (d / "config.yaml").write_text(f"seed: {seed}\nalgo:\n  name: {algo}\n")
    (d / "eval.json").write_text(json.dumps(summary))
    return d


def _cruise_npz(path, E=3, T=10, dt=0.1):
    """A hand-made cruise rollout: episode 1 ends after 4 steps and is unsafe."""
    t = np.arange(T + 1) * dt
    d = 100.0 - 5.0 * t[None] - np.arange(E)[:, None]
    v = np.full((E, T + 1), 20.0) - t[None]
    state = np.stack((d, v), -1)
    control = np.full((E, T, 1), 0.1)
    state[1, 5:] = np.nan
    control[1, 4:] = np.nan
    h = (d - 1.8 * v)[..., None]
    np.savez(
        path,
        t=t,
        dt=dt,
        state=state,
        control=control,
        h=h,
        clf=(v - 24.0) ** 2,
        barrier_names=np.array(["headway"]),
        episode_safe=np.array([True, False, True]),
    )


def _docking_npz(path, E=2, T=8):
    t = np.arange(T + 1) * 0.1
    px = np.linspace(100.0, 50.0, T + 1)[None].repeat(E, 0)
    py = np.zeros((E, T + 1)) + np.arange(E)[:, None]
    phi = 0.01 * t[None].repeat(E, 0)
    state = np.stack((px, py, -np.ones_like(px), np.zeros_like(px), phi), -1)
    np.savez(
        path,
        t=t,
        dt=0.1,
        state=state,
        control=np.zeros((E, T, 2)),
        h=np.full((E, T + 1, 1), 0.01),
        clf=np.ones((E, T + 1)),
        barrier_names=np.array(["los_cone"]),
        port_angle=phi,
        rho=np.full(E, 2.4),
        gamma=np.full(E, np.deg2rad(10.0)),
    )


def _inspection_npz(path, E=2, T=6):
    t = np.arange(T + 1) * 10.0
    a = np.linspace(0, 1, T + 1)
    state = np.zeros((E, T + 1, 6))
    state[..., 0], state[..., 1] = 60 * np.cos(a), 60 * np.sin(a)
    np.savez(
        path,
        t=t,
        dt=10.0,
        state=state,
        control=np.zeros((E, T, 3)),
        h=np.ones((E, T + 1, 3)),
        barrier_names=np.array(["keep_out", "keep_in", "sun"]),
        coverage=np.linspace(0.1, 0.5, T + 1)[None].repeat(E, 0),
        chief_radius=np.full(E, 10.0),
        deputy_radius=np.full(E, 5.0),
        keep_in_radius=np.full(E, 800.0),
    )


@pytest.fixture
def runs(tmp_path):
    """Two training grids (GRU+PPO with two seeds, LSTM+SAC) plus fixed baselines."""
    out = tmp_path / "outputs"
    g0 = _summary("cruise", "ppo", "gru", 3.0, 0.5, (2.8, 3.0, 3.2), 0.98, 0.97, 0.01, unit="g0*s")
    g1 = _summary("cruise", "ppo", "gru", 4.0, 0.7, (3.8, 4.0, 4.2), 0.96, 0.95, 0.03, unit="g0*s")
    s0 = _summary("cruise", "sac", "lstm", 2.5, 0.25, (2.4, 2.5, 2.6), 0.9, 0.9, 0.1, unit="g0*s")
    _run(out, "ppo", "gru", "cruise", 0, g0)
    _run(out, "ppo", "gru", "cruise", 1, g1)
    _run(out, "sac", "lstm", "cruise", 0, s0)
    fixed = out / "eval" / "fixed" / "cruise"
    fixed.mkdir(parents=True)
    fc = _summary("cruise", "fixed", "none", 4.5, 0.2, (4.4, 4.5, 4.6), 1.0, 1.0, 0.0, unit="g0*s")
    (fixed / "eval.json").write_text(json.dumps(fc))
    _cruise_npz(fixed / "trajectories.npz")
    m = _summary("docking", "ppo", "mamba2", 6.26, 1.7, (5.14, 6.02, 7.17), 0.979, 0.97, 0.02, 0.95)
    _docking_npz(_run(out, "ppo", "mamba2", "docking", 3, m) / "trajectories.npz")
    fd = out / "eval" / "fixed" / "docking"
    fd.mkdir(parents=True)
    f = _summary("docking", "fixed", "none", 1.95, 0.114, (1.87, 1.94, 2.03), 1.0, 1.0, 0.0, 0.0)
    (fd / "eval.json").write_text(json.dumps(f))
    fi = out / "eval" / "fixed" / "inspection"
    fi.mkdir(parents=True)
    f = _summary(
        "inspection", "fixed", "none", 6.59, 1.38, (5.71, 6.55, 7.58), 0.994, 0.99, 0.0, 0.996
    )
    (fi / "eval.json").write_text(json.dumps(f))
    _inspection_npz(fi / "trajectories.npz")
    return out


def _md_rows(text):
    """``{(task label, case): [cells]}`` of the Markdown table (the task is on a group's
    first row only)."""
    rows, task = {}, None
    for line in text.splitlines():
        if not line.startswith("| ") or line.startswith("| Task"):
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        task = cells[0] or task
        rows[(task, cells[1])] = cells[2:]
    return rows


class TestReport:
    def test_collect_and_group(self, runs):
        recs = collect([runs])
        assert len(recs) == 7
        groups = group(recs)
        assert list(groups) == ["cruise", "docking", "inspection"]  # the paper's order
        assert [c.label for c in groups["cruise"]] == ["Fixed ICCBF", "LSTM+SAC", "GRU+PPO"]
        gru = groups["cruise"][2]
        assert [r.seed for r in gru.records] == [0, 1]
        mean, std = gru.stat("fuel_mean", "fuel_std")
        assert mean == pytest.approx(3.5) and std == pytest.approx(math.sqrt(0.5))  # ddof=1
        assert groups["docking"][1].records[0].seed == 3

    def test_markdown_table(self, runs, tmp_path):
        report([runs], tmp_path / "rep", figures=False, log=lambda s: None)
        rows = _md_rows((tmp_path / "rep" / "table3.md").read_text())
        cc = "Cruise Control (g0·s)"
        # cells: seeds, fuel, quartiles, safe, completion, safe continuous, QP failures
        assert rows[(cc, "GRU+PPO")] == [
            "2",
            "3.50 ± 0.707",  # mean ± std (ddof=1) of the per-seed means 3.0 and 4.0
            "[3.30, 3.50, 3.70]",  # the per-seed quartiles' means
            "97.0 ± 1.41",
            "--",  # cruise control has no completion
            "96.0 ± 1.41",
            "2.00 ± 1.41",
        ]
        # one seed: the episodes' spread; the lowest fuel and quartiles of the task in bold
        assert rows[(cc, "LSTM+SAC")] == [
            "1",
            "**2.50 ± 0.250**",
            "[**2.40**, **2.50**, **2.60**]",
            "90.0",
            "--",
            "90.0",
            "10.0",
        ]
        # the fixed baseline is the safest and never fails its QP
        assert rows[(cc, "Fixed ICCBF")] == [
            "1",
            "4.50 ± 0.200",
            "[4.40, 4.50, 4.60]",
            "**100**",
            "--",
            "**100**",
            "**0.00**",
        ]
        dock = "Cooperative Docking (m/s)"
        assert rows[(dock, "Fixed ICCBF")][1] == "**1.95 ± 0.114**"
        assert rows[(dock, "Fixed ICCBF")][3:5] == ["**100**", "0.00"]
        assert rows[(dock, "Mamba2+PPO")][1:5] == [
            "6.26 ± 1.70",
            "[5.14, 6.02, 7.17]",
            "97.9",
            "**95.0**",
        ]
        # a task with a single case has nothing to compare: no bold
        insp = rows[("Cooperative Inspection (m/s)", "Fixed ICCBF")]
        assert insp[1:5] == ["6.59 ± 1.38", "[5.71, 6.55, 7.58]", "99.4", "99.6"]
        assert not any("**" in c for c in insp)

    def test_table_beside_the_papers(self, runs, tmp_path):
        """Every cell of ours and of the paper's Table 3, each side where it exists."""
        report([runs], tmp_path / "rep", figures=False, log=lambda s: None)
        rows = _md_rows((tmp_path / "rep" / "table3_vs_paper.md").read_text())
        dock = "Cooperative Docking (m/s)"
        # cells: seeds, frames, minutes, fuel ours/paper, safe ours/paper, compl. ours/paper
        assert rows[(dock, "Mamba2+PPO")][3:] == ["6.26", "6.26", "97.9", "97.9", "95.0", "95.0"]
        assert rows[(dock, "Fixed ICCBF")][4] == "--"  # not in the paper
        assert rows[(dock, "GRU+SAC")][:1] == ["not run"]
        assert rows[(dock, "GRU+SAC")][-5:] == ["7.39", "", "4.80", "", "2.20"]
        gru = rows[("Cruise Control (g0·s)", "GRU+PPO")]
        assert gru[0] == "2" and gru[3:5] == ["3.50", "3.29"]  # mean of the two seeds
        assert ("Adversarial Inspection", "Mamba2+PPO") in rows  # no task of ours: all listed

    def test_latex_table(self, runs, tmp_path):
        report([runs], tmp_path / "rep", figures=False, log=lambda s: None)
        tex = (tmp_path / "rep" / "table3.tex").read_text()
        lines = tex.splitlines()
        assert r"\multirow{3}{*}{Cruise Control}" in lines
        assert r"\multirow{2}{*}{Cooperative Docking}" in lines
        assert (
            r"& GRU+PPO & 2 & $3.50 \pm 0.707$ & $[3.30,\,3.50,\,3.70]$ & $97.0 \pm 1.41$ & -- "
            r"& $96.0 \pm 1.41$ & $2.00 \pm 1.41$ \\"
        ) in lines
        assert (
            r"& LSTM+SAC & 1 & $\mathbf{2.50 \pm 0.250}$ & "
            r"$[\mathbf{2.40},\,\mathbf{2.50},\,\mathbf{2.60}]$ & 90.0 & -- & 90.0 & 10.0 \\"
        ) in lines
        assert (
            r"& Fixed ICCBF & 1 & $4.50 \pm 0.200$ & $[4.40,\,4.50,\,4.60]$ & "
            r"$\mathbf{100}$ & -- & $\mathbf{100}$ & $\mathbf{0.00}$ \\"
        ) in lines
        assert r"& Mamba2+PPO & 1 & $6.26 \pm 1.70$" in tex and r"$\mathbf{95.0}$" in tex
        # groups in order, each closed by a rule
        order = [i for i, ln in enumerate(lines) if ln.startswith(r"\multirow")]
        assert [lines[i].split("{")[-1][:-1] for i in order] == [
            "Cruise Control",
            "Cooperative Docking",
            "Cooperative Inspection",
        ]
        assert lines[order[1] - 1] == r"\hline" and tex.rstrip().endswith(r"\end{table*}")

    def test_figures_and_printout(self, runs, tmp_path, capsys):
        out = tmp_path / "rep"
        assert main([str(runs), "--out", str(out), "--trajectories", "2"]) == 0
        printed = capsys.readouterr().out
        expected = [
            "table3.md",
            "table3.tex",
            "traj_cruise_fixed.png",
            "scatter_cruise.png",
            "traj_docking_ppo.png",
            "scatter_docking.png",
            "traj_inspection_fixed.png",
            "scatter_inspection.png",
            "scatter_cooperative.png",
        ]
        for name in expected:
            assert (out / name).stat().st_size > 0, name
            assert f"wrote {out / name}" in printed
        for name in ("traj_cruise_ppo.png", "traj_cruise_sac.png", "traj_docking_fixed.png"):
            assert not (out / name).exists()
        # cases without trajectories are named in a note, not an error
        assert "note: no trajectory figure for cruise ppo" in printed
        assert "save_trajectories=true" in printed
        assert not (out / "scatter_adversarial.png").exists()  # no adversarial task here
        png = (out / "traj_cruise_fixed.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"

    def test_errors_name_what_was_searched(self, tmp_path, capsys):
        empty = tmp_path / "empty"
        empty.mkdir()
        with pytest.raises(FileNotFoundError, match=r"no eval.json found; searched .*empty"):
            collect([empty])
        with pytest.raises(FileNotFoundError, match="nowhere does not exist"):
            collect([tmp_path / "nowhere"])
        assert main([str(empty)]) == 1
        assert "no eval.json found" in capsys.readouterr().err
        bad = tmp_path / "bad"
        bad.mkdir()
        (bad / "eval.json").write_text(json.dumps({"task": "cruise", "algo": "ppo"}))
        with pytest.raises(ValueError, match=r"missing keys \['backbone', 'fuel_mean'"):
            collect([bad])
        (bad / "eval.json").write_text("{not json")
        with pytest.raises(ValueError, match="not valid JSON"):
            collect([bad])

    def test_duplicate_seed_is_an_error(self, runs, tmp_path):
        other = tmp_path / "other"
        s = _summary("cruise", "sac", "lstm", 9.0, 1.0, (1, 2, 3), 0.5, 0.5, 0.5)
        _run(other, "sac", "lstm", "cruise", 0, s)
        with pytest.raises(ValueError, match="two evaluations of task=cruise algo=sac"):
            collect([runs, other])
        assert len(collect([runs, runs / "ppo"])) == 7  # the same file found twice counts once

    def test_mixed_banks_are_noted(self, runs, tmp_path):
        p = runs / "ppo" / "gru" / "cruise" / "seed1" / "eval.json"
        s = json.loads(p.read_text())
        p.write_text(json.dumps({**s, "bank_seed": 7}))
        notes = []
        report([runs], tmp_path / "rep", figures=False, log=notes.append)
        assert any(n.startswith("note: cruise mixes evaluation banks") for n in notes)


@pytest.mark.parametrize(
    ("x", "s"),
    [
        (0.44, "0.440"),
        (4.023, "4.02"),
        (20.14, "20.1"),
        (1042.96, "1043"),
        (100.0, "100"),
        (0.0, "0.00"),
        (9.996, "10.0"),
        (0.0123, "0.0123"),
        (None, "--"),
        (float("nan"), "--"),
    ],
)
def test_three_significant_digits(x, s):
    assert fmt(x) == s


def test_report_on_a_real_evaluation(tmp_path):
    """``evaluate policy=fixed save_trajectories=true`` on cruise, then the report on it."""
    run = tmp_path / "eval" / "fixed" / "cruise"
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(
            config_name="evaluate",
            overrides=[
                "policy=fixed",
                "task=cruise",
                "eval.episodes=8",
                "progress=false",
                f"output_dir={run}",
                "save_trajectories=true",
            ],
        )
    summary = evaluate(cfg)
    out = tmp_path / "report"
    written = report([tmp_path], out, log=lambda s: None)
    assert {p.name for p in written} == {
        "table3.md",
        "table3.tex",
        "table3_vs_paper.md",
        "seeds.md",
        "traj_cruise_fixed.png",
        "scatter_cruise.png",
        "scatter_cooperative.png",
    }
    rows = _md_rows((out / "table3.md").read_text())
    cells = rows[("Cruise Control (g0·s)", "Fixed ICCBF")]
    assert cells[1] == f"{fmt(summary['fuel_mean'])} ± {fmt(summary['fuel_std'])}"
    q = [fmt(summary[f"fuel_q{i}"]) for i in (1, 2, 3)]
    assert cells[2] == "[" + ", ".join(q) + "]"
    assert cells[3] == fmt(100 * summary["safe_rate"])
    assert (out / "traj_cruise_fixed.png").stat().st_size > 10_000


def test_report_on_two_small_trained_runs_and_the_fixed_baseline(tmp_path):
    """Train PPO+GRU and PPO+MLP for a few hundred frames, evaluate them and the fixed
    baseline with trajectories, then check the report's rows against their eval.json."""
    from safe_metarl.train import train
    from tests.tiny import TINY

    # the scenario's own horizon (200 steps): the report's panels need whole episodes
    # no final evaluation in training: the evaluate calls below write each eval.json
    tiny = [
        *TINY,
        "total_frames=240",
        "task.settings.horizon=null",
        "logger=none",
        "eval.at_end=false",
    ]
    runs = {}
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        for backbone in ("gru", "mlp"):
            run = tmp_path / "runs" / "ppo" / backbone / "cruise" / "seed0"
            train(
                compose(
                    config_name="config",
                    overrides=[*tiny, f"backbone={backbone}", f"run_dir={run}"],
                )
            )
            ecfg = compose(
                config_name="evaluate",
                overrides=[
                    "eval.episodes=6",
                    "progress=false",
                    f"+run_dir_in={run}",
                    "save_trajectories=true",
                ],
            )
            runs[backbone] = evaluate(ecfg)
        runs["fixed"] = evaluate(
            compose(
                config_name="evaluate",
                overrides=[
                    "policy=fixed",
                    "task=cruise",
                    "eval.episodes=6",
                    "progress=false",
                    f"output_dir={tmp_path / 'runs' / 'eval' / 'fixed' / 'cruise'}",
                    "save_trajectories=true",
                ],
            )
        )
    out = tmp_path / "report"
    written = {p.name for p in report([tmp_path / "runs"], out, log=lambda s: None)}
    assert {
        "table3.md",
        "table3.tex",
        "table3_vs_paper.md",
        "traj_cruise_ppo.png",
        "traj_cruise_fixed.png",
        "scatter_cruise.png",
    } <= written
    rows = _md_rows((out / "table3.md").read_text())
    names = {"gru": "GRU+PPO", "mlp": "MLP+PPO", "fixed": "Fixed ICCBF"}
    fuels = {}
    for key, label in names.items():
        cells = rows[("Cruise Control (g0·s)", label)]
        s = runs[key]
        fuels[label] = s["fuel_mean"]
        assert cells[1].strip("*") == f"{fmt(s['fuel_mean'])} ± {fmt(s['fuel_std'])}"
        assert cells[3].strip("*") == fmt(100 * s["safe_rate"])
    best = min(fuels, key=fuels.get)  # lowest fuel in bold
    assert rows[("Cruise Control (g0·s)", best)][1].startswith("**")
    for png in {p for p in written if p.endswith(".png")}:
        assert (out / png).stat().st_size > 5_000


def _png_size(path):
    """(width, height) in pixels from a PNG's IHDR chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", path
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


class TestFigureOptions:
    """`--format pdf|svg|png --dpi N`, labels with units, legends, panel letters."""

    @pytest.mark.parametrize("format, magic", [("pdf", b"%PDF-"), ("svg", b"<?xml")])
    def test_vector_formats(self, runs, tmp_path, format, magic):
        out = tmp_path / format
        assert main([str(runs), "--out", str(out), "--trajectories", "2", "--format", format]) == 0
        names = ["traj_cruise_fixed", "traj_docking_ppo", "traj_inspection_fixed"]
        names += ["scatter_cruise", "scatter_docking", "scatter_cooperative"]
        for name in names:
            data = (out / f"{name}.{format}").read_bytes()
            assert data.startswith(magic), name
            assert not (out / f"{name}.png").exists()
        if format == "svg":
            assert b"<svg" in (out / "scatter_cooperative.svg").read_bytes()

    def test_dpi_scales_png(self, runs, tmp_path):
        sizes = {}
        for dpi in (100, 200):
            out = tmp_path / str(dpi)
            report([runs], out, n_traj=2, dpi=dpi, log=lambda s: None)
            sizes[dpi] = _png_size(out / "scatter_cruise.png")
        (w1, h1), (w2, h2) = sizes[100], sizes[200]
        assert abs(w2 - 2 * w1) <= 2 and abs(h2 - 2 * h1) <= 2, sizes

    def test_bad_format_and_dpi_name_the_choices(self, runs, tmp_path, capsys):
        with pytest.raises(
            ValueError, match=r"unknown figure format 'jpg'; valid choices: png, pdf, svg"
        ):
            report([runs], tmp_path / "x", format="jpg", log=lambda s: None)
        assert main([str(runs), "--out", str(tmp_path / "y"), "--dpi", "0"]) == 1
        assert "dpi must be a positive integer, got 0" in capsys.readouterr().err
        with pytest.raises(SystemExit):
            main([str(runs), "--format", "jpg"])  # argparse lists the choices
        assert "invalid choice: 'jpg'" in capsys.readouterr().err

    def test_labels_units_legends_and_letters(self, runs, tmp_path):
        out = tmp_path / "svg"
        report([runs], out, n_traj=2, format="svg", log=lambda s: None)

        def text(name):
            # plain text is a <text> element; maths is drawn glyph by glyph after a
            # comment that holds its source string
            svg = (out / f"{name}.svg").read_text()
            found = re.findall(r">([^<>]+)</text>|<!-- (.*?) -->", svg)
            return " ".join(a or b for a, b in found)

        cruise = text("traj_cruise_fixed")
        for label in ("headway margin", "(m)", "CLF", "m²/s²", "speed", "(m/s)", "time $t$ (s)"):
            assert label in cruise, label
        assert "h (headway)" not in cruise  # no code identifiers as labels
        for letter in ("(a)", "(b)", "(c)"):
            assert letter in cruise
        for entry in ("safe episode", "initial state", "barrier boundary"):
            assert entry in cruise, entry
        docking = text("traj_docking_ppo")
        for label in (
            "line-of-sight cone margin",
            "cone at start",
            "target centre",
            "initial position",
        ):
            assert label in docking, label
        insp = text("traj_inspection_fixed")
        for label in ("keep-out distance", "keep-in distance", "Sun-exclusion angle", "(rad)"):
            assert label in insp, label
        assert "keep-out zone" in insp and "keep-in annulus" in insp
        # one panel per task, each fuel axis with its own unit; markers explained
        coop = text("scatter_cooperative")
        assert "g0·s" in coop and "m/s" in coop and "task units" not in coop
        for entry in ("GRU", "LSTM", "Mamba2", "PPO", "SAC", "Fixed ICCBF", "(a)", "(b)", "(c)"):
            assert entry in coop, entry
        scatter = text("scatter_cruise")
        assert "fuel per episode" in scatter and "g0·s" in scatter and "± 1 std" in scatter

    def test_legends_stay_outside_the_axes(self, runs, tmp_path):
        import matplotlib

        matplotlib.use("Agg")
        from safe_metarl.report import plots as rep

        saved = []
        real = rep._save
        rep._save = lambda fig, *a: (saved.append(fig), real(fig, *a))[1]
        try:
            report([runs], tmp_path / "rep", n_traj=2, log=lambda s: None)
        finally:
            rep._save = real
        assert saved
        for fig in saved:
            fig.canvas.draw()
            assert all(ax.get_legend() is None for ax in fig.axes)  # no legend inside a panel
            assert fig.legends, fig
            box = fig.legends[0].get_window_extent()
            for ax in fig.axes:
                if ax.axison and ax.get_label() != "<colorbar>":
                    assert not box.overlaps(ax.get_window_extent()), ax.get_title()

    def test_latex_lists_every_package_it_uses(self, runs, tmp_path):
        report([runs], tmp_path / "rep", figures=False, log=lambda s: None)
        tex = (tmp_path / "rep" / "table3.tex").read_text()
        header = [ln for ln in tex.splitlines() if ln.startswith("%")]
        listed = set(re.findall(r"\\usepackage\{(\w+)\}", "\n".join(header)))
        assert {"multirow", "amsmath"} <= listed
        body = "\n".join(ln for ln in tex.splitlines() if not ln.startswith("%"))
        needs = {
            r"\multirow": "multirow",
            r"\boldsymbol": "amsmath",
            r"\text{": "amsmath",
            r"\toprule": "booktabs",
            r"\midrule": "booktabs",
            r"\bottomrule": "booktabs",
            r"\cmidrule": "booktabs",
            r"\makecell": "makecell",
            r"\num{": "siunitx",
        }
        for cmd, pkg in needs.items():
            if cmd in body:
                assert pkg in listed, (cmd, pkg)
        assert r"\multirow" in body and r"\boldsymbol" in body


class TestSeedStudy:
    """`seeds.md`: per-seed values, their spread, and Welch's comparison with Mamba2."""

    def test_welch_against_scipy_and_by_hand(self):
        from scipy import stats

        from safe_metarl.report.seeds import welch

        a, b = np.array([40.8, 44.0, 37.4]), np.array([33.0, 35.8, 32.6])
        w = welch(a, b)
        ref = stats.ttest_ind(a, b, equal_var=False)
        assert w.diff == pytest.approx(a.mean() - b.mean(), rel=1e-12)
        assert w.t == pytest.approx(ref.statistic, rel=1e-12)
        assert w.p == pytest.approx(ref.pvalue, rel=1e-10)
        va, vb = a.var(ddof=1), b.var(ddof=1)
        dof = (va / 3 + vb / 3) ** 2 / ((va / 3) ** 2 / 2 + (vb / 3) ** 2 / 2)
        assert w.dof == pytest.approx(dof, rel=1e-12)
        assert w.in_spread == pytest.approx(w.diff / math.sqrt((va + vb) / 2), rel=1e-12)
        # NaNs (a seed without the metric) are dropped, not propagated
        w2 = welch(np.append(a, np.nan), b)
        assert w2.t == pytest.approx(w.t, rel=1e-12)

    def test_welch_degenerate_spreads(self):
        from safe_metarl.report.seeds import welch

        same = welch(np.array([1.0, 1.0]), np.array([1.0, 1.0]))
        assert (same.diff, same.t, same.p) == (0.0, 0.0, 1.0)
        assert math.isnan(same.in_spread)
        apart = welch(np.array([1.0, 1.0]), np.array([0.5, 0.5]))
        assert apart.diff == 0.5 and math.isnan(apart.t) and math.isnan(apart.p)
        one = welch(np.array([1.0]), np.array([0.5, 0.7]))
        assert one.diff == pytest.approx(0.4) and math.isnan(one.t)
        assert math.isnan(welch(np.array([]), np.array([1.0, 2.0])).diff)

    @staticmethod
    def _seeds(root, backbone, completions, fuels, task="docking"):
        for s, (c, f) in enumerate(zip(completions, fuels, strict=True)):
            summ = _summary(task, "ppo", backbone, f, 0.1, (f, f, f), c, c, 1 - c, c)
            _run(root, "ppo", backbone, task, s, summ)

    def test_table_values_and_comparison(self, tmp_path):
        from safe_metarl.report.seeds import seeds_markdown

        root = tmp_path / "out"
        self._seeds(root, "mamba2", [0.408, 0.440, 0.374], [5.12, 5.32, 5.70])
        self._seeds(root, "gru", [0.330, 0.358, 0.326], [5.34, 5.26, 5.18])
        self._seeds(root, "mlp", [0.5], [4.0])  # one seed: not in the seed study
        text = seeds_markdown(group(collect([root])))
        assert "### Cooperative Docking, PPO" in text
        first = text.split("against each other backbone")[0]
        rows = {r.split("|")[1].strip(): r for r in first.splitlines() if r.startswith("| ")}
        assert "40.8, 44.0, 37.4 (**40.7 ± 3.30**)" in rows["Mamba2"]
        assert "5.34, 5.26, 5.18 (**5.26 ± 0.0800**)" in rows["GRU"]
        assert "MLP" not in rows
        assert rows["Mamba2"].split("|")[2].strip() == "0, 1, 2"  # the seeds, in order
        comp = [r for r in text.splitlines() if r.startswith("| GRU | Compl.")]
        assert len(comp) == 1
        cells = [c.strip() for c in comp[0].split("|")[1:-1]]
        assert cells[4] == "+6.93"  # 40.73 - 33.80 points
        assert cells[5].startswith("+3.22 (")  # Welch's t, session 7's hand computation
        fuel = next(r for r in text.splitlines() if r.startswith("| GRU | Fuel"))
        assert "| +0.120 |" in fuel

    def test_no_seed_study_yet_still_writes_the_page(self, runs, tmp_path):
        # `runs` has one task with two seeds of a single backbone: no comparison to make
        report([runs], tmp_path / "rep", figures=False, log=lambda s: None)
        text = (tmp_path / "rep" / "seeds.md").read_text()
        assert "No task has two backbones with two or more seeds yet." in text

    def test_figure_draws_every_seed_and_the_spread(self, tmp_path):
        import matplotlib

        matplotlib.use("Agg")
        from safe_metarl.report import plots as rep

        root = tmp_path / "out"
        self._seeds(root, "mamba2", [0.408, 0.440, 0.374], [5.12, 5.32, 5.70])
        self._seeds(root, "gru", [0.330, 0.358, 0.326], [5.34, 5.26, 5.18])
        self._seeds(root, "mlp", [0.5], [4.0])  # one seed: not in the figure
        saved = []
        real = rep._save
        rep._save = lambda fig, *a: (saved.append(fig), real(fig, *a))[1]
        try:
            path = rep.plot_seeds(group(collect([root])), tmp_path)
        finally:
            rep._save = real
        assert path == tmp_path / "seeds.png" and path.stat().st_size > 0
        (fig,) = saved
        axes = [ax for ax in fig.axes if ax.axison]
        assert len(axes) == 3  # one task and algorithm x (completion, safe, fuel)
        comp, fuel = axes[0], axes[2]
        assert [t.get_text() for t in comp.get_xticklabels()] == ["GRU", "Mamba2"]
        dots = [ln.get_ydata() for ln in comp.get_lines() if ln.get_marker() == "o"]
        np.testing.assert_allclose(dots[1], [40.8, 44.0, 37.4])  # Mamba2, in %
        bars = fuel.containers  # one errorbar per backbone with two or more seeds
        assert len(bars) == 2
        gru = np.array([5.34, 5.26, 5.18])
        line, _caps, (cols,) = bars[0]
        np.testing.assert_allclose(np.asarray(line.get_ydata(), float), [gru.mean()])
        seg = cols.get_segments()[0]
        want = gru.mean() + np.array([-1.0, 1.0]) * gru.std(ddof=1)
        np.testing.assert_allclose(np.sort(seg[:, 1]), want)
        assert "m/s" in fuel.get_ylabel()
        fig.canvas.draw()
        box = fig.legends[0].get_window_extent()
        assert not any(box.overlaps(ax.get_window_extent()) for ax in axes)

    def test_no_seed_study_no_figure(self, runs, tmp_path):
        from safe_metarl.report.plots import plot_seeds

        assert plot_seeds(group(collect([runs])), tmp_path) is None
        assert not (tmp_path / "seeds.png").exists()
