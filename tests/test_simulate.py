"""`lagrax simulate`: the bare command works, outputs have the documented shapes, bad options
exit with status 2 and one clear line."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from lagrax import cli
from lagrax.simulate import tracking_metrics

STEPS = ["--steps", "40", "--quiet"]


def test_bare_command_writes_the_documented_outputs(tmp_path, capsys):
    assert cli.main(["simulate", "--steps", "40", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "lagrax simulate: two-link, pid, B = 1" in out and "rmse [rad]" in out
    data = np.load(tmp_path / "trajectories.npz")
    assert data["t"].shape == (41,)
    assert data["q"].shape == (1, 41, 2) and data["qd"].shape == (1, 41, 2)
    assert data["tau"].shape == (1, 40, 2) and data["q_ref"].shape == (41, 2)
    assert data["diverged"].shape == (1,) and not data["diverged"].any()
    np.testing.assert_allclose(data["q_ref"][0], [0.5, -0.3])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["config"]["controller"] == "pid" and summary["batch"] == 1
    assert set(summary["metrics"]) == {
        "rmse",
        "max_error",
        "overshoot",
        "rise_time",
        "settling_time",
        "steady_state_error",
        "peak_torque",
    }
    assert summary["metrics"]["max_error"]["link1"]["mean"] == pytest.approx(0.5)
    assert (tmp_path / "tracking.png").stat().st_size > 1000


def test_randomised_batch(tmp_path):
    args = ["simulate", "--batch", "5", "--randomize", "payload=0:2,mass=0.2", "--randomize"]
    args += ["q0=0.05", "--reference", "quintic:1,-0.8:0.02", "--controller", "pd-gravity"]
    args += ["--unroll", "3"]
    assert cli.main(args + ["--no-plot", "--out", str(tmp_path)] + STEPS) == 0
    data = np.load(tmp_path / "trajectories.npz")
    assert data["q"].shape == (5, 41, 2) and data["q_ref"].shape == (5, 41, 2)  # q0 varies
    assert np.all((0 <= data["payload"]) & (data["payload"] <= 2))
    assert np.all((0.8 <= data["mass_scale"]) & (data["mass_scale"] <= 1.2))
    np.testing.assert_allclose(data["q"][:, 0], data["q0"])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["config"]["batched"] == ["q0", "system", "reference"]
    assert summary["config"]["unroll"] == 3
    assert summary["metrics"]["rmse"]["link2"]["count"] == 5


def test_both_sweeps_give_the_same_trajectories(tmp_path):
    # --sweep sets the chain's sweep form (the two-link arm's default is scalar); both forms
    # are the same dynamics to round-off (float64)
    runs = {}
    for sweep in ("auto", "stacked"):
        out = tmp_path / sweep
        assert cli.main(["simulate", "--sweep", sweep, "--no-plot", "--out", str(out), *STEPS]) == 0
        runs[sweep] = np.load(out / "trajectories.npz")
        config = json.loads((out / "summary.json").read_text())["config"]
        assert config["sweep"] == sweep
        assert config["sweep_resolved"] == {"auto": "scalar", "stacked": "stacked"}[sweep]
    assert np.abs(runs["auto"]["q"] - runs["stacked"]["q"]).max() > 0  # really another form
    for key in ("q", "qd", "tau"):
        np.testing.assert_allclose(runs["stacked"][key], runs["auto"][key], rtol=0, atol=1e-10)


def test_auto_takes_scalars_for_a_long_run_of_a_longer_chain(tmp_path, monkeypatch):
    # --sweep auto: scalars for a long PID run of a chain of more than 3 joints on the CPU
    # (compiled in, they compile about as fast as stacked and run 3x faster; a randomised
    # plant's geometry is compiled in too), stacked for a short run. The threshold is lowered
    # to keep the runs small.
    from lagrax import simulate

    monkeypatch.setattr(simulate, "_SCALAR_WORK", 2 * 40)
    runs = {
        "long": ["--batch", "2"],
        "short": [],
        "randomised": ["--batch", "2", "--randomize", "payload=0:1"],
    }
    forms = {}
    for name, extra in runs.items():
        out = tmp_path / name
        args = ["simulate", "--system", "arm6", *extra, "--no-plot", "--out", str(out), *STEPS]
        assert cli.main(args) == 0
        forms[name] = json.loads((out / "summary.json").read_text())["config"]["sweep_resolved"]
    assert forms == {"long": "scalar", "short": "stacked", "randomised": "scalar"}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--kp", "1,2,3"], "--kp: expected 1 or 2 values (one per joint), got 3"),
        (["--kp", "one"], "--kp: expected a comma-separated list of numbers"),
        (["--reference", "spiral:1"], "--reference: unknown kind 'spiral'"),
        (["--reference", "quintic"], "--reference quintic: missing Q"),
        (["--randomize", "payload=2:1"], "--randomize payload=LO:HI needs 0 <= LO <= HI"),
        (["--randomize", "colour=1"], "--randomize: expected KEY=SPEC"),
        (["--system", "nonexistent"], "--system: 'nonexistent' is not two-link"),
        (["--batch", "0"], "--batch must be >= 1"),
        (["--dt", "-1"], "--dt must be a positive number of seconds"),
        (["--unroll", "0"], "--unroll must be >= 1"),
        (["--anti-windup", "conditional"], "--anti-windup needs --torque-limit"),
        (["--controller", "computed-torque", "--kp", "1"], "do not apply to --controller"),
        (["--torque-limit", "0"], "--torque-limit must be positive"),
    ],
)
def test_bad_options_exit_2_with_one_clear_line(args, message, tmp_path, capsys):
    code = cli.main(["simulate", *args, "--out", str(tmp_path), *STEPS])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("command", ["simulate", "autotune", "identify"])
def test_a_negative_seed_is_refused_by_every_command(command, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([command, "--seed", "-1"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Traceback" not in err
    assert "argument --seed: expected a non-negative integer, got '-1'" in err, err


def test_ctrl_c_writes_the_cycles_that_finished(tmp_path, monkeypatch, capsys):
    import tqdm

    from lagrax import simulate

    plain = tqdm.tqdm

    class Interrupting(plain):
        def update(self, n=1):
            if self.n >= 20:  # Ctrl-C in the update after the third chunk ran
                raise KeyboardInterrupt
            return super().update(n)

    monkeypatch.setattr(tqdm, "tqdm", Interrupting)
    monkeypatch.setattr(simulate, "_chunk", lambda steps, work, quiet: 10)  # a progress bar
    args = ["simulate", "--batch", "2", "--steps", "40", "--no-plot", "--out", str(tmp_path)]
    assert cli.main(args) == 0
    assert "interrupted: the first 30 of 40 cycles kept" in capsys.readouterr().out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interrupted"] and summary["steps_done"] == 30
    data = np.load(tmp_path / "trajectories.npz")
    assert data["q"].shape == (2, 31, 2) and data["tau"].shape == (2, 30, 2)
    assert data["t"].shape == (31,)
    monkeypatch.setattr(tqdm, "tqdm", plain)  # the same run, uninterrupted
    assert cli.main([*args[:-1], str(tmp_path / "full")]) == 0
    full = np.load(tmp_path / "full" / "trajectories.npz")
    np.testing.assert_array_equal(data["q"], full["q"][:, :31])
    np.testing.assert_array_equal(data["tau"], full["tau"][:, :30])


def test_ctrl_c_before_anything_finished_is_one_line_and_status_130(monkeypatch, capsys):
    from lagrax import simulate

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(simulate, "_check_scalars", interrupted)
    assert cli.main(["simulate", *STEPS]) == 130
    assert capsys.readouterr().err == "lagrax simulate: interrupted\n"


def test_a_cache_dir_that_cannot_be_made_exits_2(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    code = cli.main(["simulate", "--cache-dir", str(tmp_path / "file" / "cache"), *STEPS])
    err = capsys.readouterr().err
    assert code == 2 and "--cache-dir: cannot create" in err, err


def test_the_compilation_cache_is_written_then_read_with_the_same_results(tmp_path):
    """Two runs of one command in fresh processes (the cache is process-wide JAX state): the
    first stores its programs in --cache-dir, the second reads them and writes the same
    trajectories."""
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k != "LAGRAX_CACHE_DIR"}
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"  # store even the fast compiles
    runs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        argv = ["simulate", "--cache-dir", str(cache), "--out", str(out), "--no-plot"]
        subprocess.run(
            [sys.executable, "-m", "lagrax.cli", *argv, *STEPS], env=env, check=True, timeout=300
        )
        if k == 0:
            stored = sorted(p.name for p in cache.iterdir())
            assert stored, "nothing was written to the cache"
        runs.append(np.load(out / "trajectories.npz"))
    assert sorted(p.name for p in cache.iterdir()) == stored  # the second run compiled nothing new
    for name in ("q", "qd", "tau"):
        np.testing.assert_array_equal(runs[0][name], runs[1][name])


def test_argparse_errors_exit_2_without_a_traceback():
    result = subprocess.run(
        [sys.executable, "-m", "lagrax.cli", "simulate", "--integrator", "leapfrog"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert "invalid choice: 'leapfrog'" in result.stderr and "Traceback" not in result.stderr


def test_tracking_metrics_of_a_known_response():
    # A first-order step response q = 1 - exp(-t/tau), reference 1: closed-form metrics.
    tau_c = 0.1
    t = np.linspace(0.0, 2.0, 2001)
    q = (1 - np.exp(-t / tau_c))[:, None]
    ref = np.ones_like(q)
    m = tracking_metrics(t, q, ref, np.full((2000, 1), 3.0))
    np.testing.assert_allclose(m["rise_time"], tau_c * np.log(9), atol=2e-3)  # 10% -> 90%
    np.testing.assert_allclose(m["settling_time"], tau_c * np.log(50), atol=2e-3)  # 2% band
    np.testing.assert_allclose(m["overshoot"], 0.0)
    np.testing.assert_allclose(m["max_error"], 1.0)
    np.testing.assert_allclose(m["peak_torque"], 3.0)
    np.testing.assert_allclose(m["rmse"], np.sqrt(np.mean(np.exp(-2 * t / tau_c))), rtol=1e-12)
    still = tracking_metrics(t, np.zeros_like(q), np.zeros_like(q), np.zeros((2000, 1)))
    assert np.isnan(still["overshoot"][0]) and np.isnan(still["rise_time"][0])
    late = q.copy()
    late[-1] = 2.0  # leaves the band at the last sample: never settles
    batch = tracking_metrics(
        t, np.stack([q, late]), np.stack([ref, ref]), np.full((2, 2000, 1), 3.0)
    )
    for metric, values in batch.items():  # a batch gives each rollout's metrics
        np.testing.assert_array_equal(values[0], m[metric], err_msg=metric)
    assert np.isnan(batch["settling_time"][1, 0]) and batch["overshoot"][1, 0] == 100.0
