"""The command line: simulate and plot write real run folders; bad input exits 2 and writes nothing."""

import json
import subprocess
import sys

import numpy as np
import pytest

from rd2oc_swarm.cli import main

SMALL = ["--agents", "3", "--samples", "80", "--steps", "15", "--quiet"]


def test_simulate_writes_a_complete_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", "sphere", *SMALL, "--out", str(out)]) == 0
    assert f"run written to {out}" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    for key in (
        "coverage_progress",
        "w2",
        "w2_static",
        "steps",
        "agents",
        "samples",
        "alpha_convention",
        "wall_seconds",
    ):
        assert key in metrics
    assert (metrics["agents"], metrics["samples"], metrics["steps"]) == (3, 80, 15)
    assert 0.0 < metrics["coverage_progress"] <= 1.0 and metrics["w2"] > 0
    with np.load(out / "trajectory.npz") as data:
        assert data["positions"].shape == (16, 3, 3) and data["velocities"].shape == (16, 3, 3)
        assert data["controls"].shape == (15, 3, 3)
        assert data["samples"].shape == (80, 3) and data["final_weights"].shape == (80,)
        # Every position lies on the unit sphere.
        np.testing.assert_allclose(np.linalg.norm(data["positions"], axis=-1), 1.0, atol=1e-9)
    assert (out / "trajectories.png").stat().st_size > 10_000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left


def test_same_seed_same_run(tmp_path):
    runs = []
    for name in ("a", "b"):
        assert main(["simulate", "--scenario", "flat", *SMALL, "--no-plot", "--out", str(tmp_path / name)]) == 0
        with np.load(tmp_path / name / "trajectory.npz") as data:
            runs.append(data["positions"])
    np.testing.assert_array_equal(*runs)


def test_plot_redraws_from_the_files(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", "flat", *SMALL, "--no-plot", "--out", str(out)]) == 0
    assert not (out / "trajectories.png").exists()
    assert main(["plot", str(out)]) == 0
    assert (out / "trajectories.png").stat().st_size > 10_000


def test_unknown_scenario_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", "nope", "--out", str(out)]) == 2
    assert "unknown name 'nope'; known: flat, paper, sphere" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    "argv, message",
    [(["--steps", "0"], "expected a positive integer"), (["--seed", "-1"], "expected a non-negative integer")],
)
def test_bad_flags_exit_2_and_write_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_info:
        main(["simulate", *argv, "--out", str(out)])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    "toml, message",
    [
        ("[control]\ndt = 0.0\n", "control.dt: expected a number > 0"),
        ("[control]\nhorizon = 0\n", "control.horizon"),
        ("[manifold]\nkind = 'ellipsoid'\naxes = [3, 0, 1]\n", r"manifold.axes[1]"),
        ("[agents]\ncapacity = -3\n", "agents.capacity"),
        ("[agents]\nspeed = 3\n", "unknown key 'agents.speed'"),
        ("[comm]\nrange = 10.0\n", "comm.range: must be below"),
    ],
)
def test_bad_config_values_are_named(tmp_path, capsys, toml, message):
    cfg = tmp_path / "bad.toml"
    base = "[manifold]\nkind = 'sphere'\n" if "[manifold]" not in toml else ""
    cfg.write_text(base + toml)
    out = tmp_path / "run"
    assert main(["simulate", "--config", str(cfg), "--quiet", "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_target_file_with_bad_points_is_rejected(tmp_path, capsys):
    pts = np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0]])
    np.save(tmp_path / "target.npy", pts)
    cfg = tmp_path / "file.toml"
    cfg.write_text("[manifold]\nkind = 'sphere'\n[target]\nkind = 'file'\npath = 'target.npy'\n")
    assert main(["simulate", "--config", str(cfg), "--quiet", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "target.npy" in err and "row 1" in err
    off = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.5]])
    np.save(tmp_path / "target.npy", off)
    assert main(["simulate", "--config", str(cfg), "--quiet", "--out", str(tmp_path / "run")]) == 2
    assert "row 1" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_existing_non_empty_out_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["simulate", "--scenario", "flat", *SMALL, "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_console_entry_point_runs_as_a_process(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rd2oc_swarm.cli",
            "simulate",
            "--scenario",
            "flat",
            *SMALL,
            "--no-plot",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert (out / "metrics.json").exists()


def test_an_out_that_cannot_be_created_is_one_line_and_exit_2(tmp_path, capsys):
    (tmp_path / "file").write_text("a file, not a folder")
    out = tmp_path / "file" / "run"
    assert main(["simulate", "--scenario", "flat", *SMALL, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rd2oc-swarm simulate: error: --out: cannot create") and err.count("\n") == 1
    assert "Traceback" not in err
