"""`lagrax identify`: a small simulated run writes the documented files with the right contents,
a data file works, and bad options exit with status 2 and one clear line.

Small sizes: 1 s records, 60 L-BFGS iterations, planar_3link (the chain of
tests/optimize/test_identify.py, so the regressor's compiled block is shared in one session).
"""

import csv
import json

import numpy as np
import pytest

from lagrax import cli

SMALL = ["--system", "planar_3link", "--duration", "1", "--iters", "60", "--quiet"]


def test_simulated_run_writes_parameters_errors_and_plot(tmp_path, capsys):
    args = ["identify", *SMALL[:-1], "--payload-at", "0.3,0,0", "--out", str(tmp_path)]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "lagrax identify: planar_3link (mjx simulation, payload 0.5 kg" in out
    assert "least squares" in out and "consistent fit" in out
    summary = json.loads((tmp_path / "parameters.json").read_text())
    ident = summary["identifiability"]
    assert ident["rank"] == 9 and ident["n_parameters"] == 30
    assert ident["status"]["link1.m"] == "unidentifiable"
    assert len(ident["base_parameters"]) == 9
    assert set(summary["methods"]) == {"ls", "consistent"}
    fit = summary["methods"]["consistent"]
    assert all(fit["physical"].values())  # the log-Cholesky fit is physical by construction
    # noise-free MJX data: least squares recovers the base parameters, payload included
    assert summary["methods"]["ls"]["base_relative_error"] < 1e-6
    assert max(summary["methods"]["ls"]["held_out_nmse"].values()) < 1e-10
    assert max(fit["held_out_nmse"].values()) < 1e-4
    truth = summary["truth"]["links"]["link3"]["m"]
    assert truth == pytest.approx(1.0 + 0.5)  # the 1 kg rod and the hidden payload
    assert summary["truth"]["payload_at_m"] == [0.3, 0.0, 0.0]
    assert set(fit["links"]["link2"]) >= {"m", "mc_x", "I_zz"}
    rows = list(csv.DictReader((tmp_path / "errors.csv").open()))
    assert [(r["method"], r["joint"]) for r in rows] == [
        (m, j) for m in ("ls", "consistent") for j in ("link1", "link2", "link3")
    ]
    assert all(float(r["held_out_torque_nmse"]) < 1e-4 for r in rows)
    assert (tmp_path / "fit.png").stat().st_size > 1000
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporaries


def test_data_file(tmp_path):
    from lagrax.dynamics import load_model
    from lagrax.optimize import exciting_trajectory, from_inverse_dynamics, save_dataset

    arm = load_model("planar_3link")
    ds = from_inverse_dynamics(arm, exciting_trajectory(3, frequency=0.5), duration=2.0, dt=1e-2)
    save_dataset(tmp_path / "data.npz", ds)
    args = ["identify", str(tmp_path / "data.npz"), "--method", "ls", "--subsample", "1"]
    assert cli.main([*args, "--no-plot", "--quiet", "--out", str(tmp_path / "o")]) == 0
    summary = json.loads((tmp_path / "o" / "parameters.json").read_text())
    assert set(summary["methods"]) == {"ls"} and "truth" not in summary
    assert summary["samples"] == {"train": 150, "fit": 150, "held_out": 50}
    assert max(summary["methods"]["ls"]["held_out_nmse"].values()) < 1e-10
    assert not (tmp_path / "o" / "fit.png").exists()
    np.testing.assert_allclose(summary["methods"]["ls"]["links"]["link3"]["mc_x"], 1.0 * 0.15)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--payload", "-1"], "--payload must be >= 0 kg, got -1.0"),
        (["--noise", "nan"], "--noise must be >= 0 rad"),
        (["--duration", "0"], "--duration must be a positive number, got 0.0"),
        (["--holdout", "1.5"], "--holdout must be a fraction between 0 and 1"),
        (["--window", "20"], "--window must be an odd number >= 5"),
        (["--iters", "0"], "--iters must be >= 1"),
        (["--payload-at", "1,2"], "--payload-at: expected 1 or 3 values (X,Y,Z), got 2"),
        (["--duration", "0.01"], "gives 10 samples; need at least 16"),
        (["--duration", "0.1", "--noise", "1e-3"], "gives 100 samples; need at least 111"),
        (["--system", "no_such_arm"], "--system: 'no_such_arm' is not two-link, a shipped model"),
        (["missing.npz"], "no such data file 'missing.npz'"),
        (["missing.npz", "--simulate"], "give a data file or --simulate, not both"),
    ],
)
def test_bad_options_exit_2_with_a_message(args, message, capsys, tmp_path):
    assert cli.main(["identify", *args, "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lagrax identify: error: ") and message in err, err
    assert "Traceback" not in err


def test_data_file_of_the_wrong_arm(tmp_path, capsys):
    z = np.zeros((40, 2))
    np.savez(tmp_path / "two.npz", q=z, qd=z, qdd=z, tau=z)
    assert cli.main(["identify", str(tmp_path / "two.npz"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "has 2 joints but --system planar_3link has 3" in err


def test_unknown_method_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["identify", "--method", "magic"])
    assert e.value.code == 2
    assert "invalid choice: 'magic'" in capsys.readouterr().err


def test_noisy_positions_from_lagrax(tmp_path):
    """1 mrad on q, qd and qdd by Savitzky-Golay: held-out torque nMSE still under 1 %."""
    args = ["identify", *SMALL, "--source", "lagrax", "--noise", "1e-3", "--method", "ls"]
    assert cli.main([*args, "--no-plot", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "parameters.json").read_text())
    assert summary["samples"]["train"] == 1000 - 100  # the filter's edges are dropped
    assert max(summary["methods"]["ls"]["held_out_nmse"].values()) < 1e-2


def test_hidden_damping_in_mjx_is_identified_as_viscous_friction(tmp_path):
    """MJX plays a damped plant (to_mjcf: joint damping, eulerdamp off, so its Euler is explicit
    like lagrax's); --friction recovers the damping exactly from noise-free data."""
    args = ["identify", *SMALL, "--viscous", "0.3,0.2,0.1", "--friction", "--method", "ls"]
    assert cli.main([*args, "--no-plot", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "parameters.json").read_text())
    assert summary["identifiability"]["n_parameters"] == 36
    ls, truth = summary["methods"]["ls"], summary["truth"]["links"]
    for link, fv in zip(("link1", "link2", "link3"), (0.3, 0.2, 0.1), strict=True):
        assert truth[link]["fv"] == fv and truth[link]["fc"] == 0.0
        assert ls["links"][link]["fv"] == pytest.approx(fv, rel=1e-6)
        assert abs(ls["links"][link]["fc"]) < 1e-6
    assert ls["base_relative_error"] < 1e-6
    assert max(ls["held_out_nmse"].values()) < 1e-10


def test_hidden_coulomb_friction(tmp_path, capsys):
    args = ["identify", *SMALL, "--coulomb", "0.5", "--viscous", "0.2", "--out", str(tmp_path)]
    assert cli.main(args) == 2  # MJX cannot play Coulomb friction
    assert "--coulomb needs --source lagrax" in capsys.readouterr().err
    args += ["--source", "lagrax", "--friction", "--method", "ls", "--no-plot"]
    assert cli.main(args) == 0
    ls = json.loads((tmp_path / "parameters.json").read_text())["methods"]["ls"]
    assert ls["links"]["link2"]["fc"] == pytest.approx(0.5, rel=1e-8)
    assert ls["links"]["link2"]["fv"] == pytest.approx(0.2, rel=1e-8)
    assert cli.main([*args, "--viscous", "-1"]) == 2
    assert "--viscous must be finite and >= 0" in capsys.readouterr().err
