"""Controller settings in the study (``eval --config``, RunSpec.settings) and the sweep's
pieces that need no Ray: parsing, the TOML it writes, the choice of the best trial."""

import argparse
import math

import pytest

from dfav_fc import settings as reg
from ground_tools.evaluation import study_settings
from ground_tools.study.grid import RunSpec, build_specs, settings_pairs
from ground_tools.study.ray_backend import is_loopback
from ground_tools.sweep import (
    SweepConfig,
    SweepParam,
    best_row,
    objective_m,
    parse_param,
    parse_seed_list,
    write_toml,
)

LEARNER_KEYS = {"learner_baseline_samples", "learner_recovery_samples",
                "learner_samples_per_term", "learner_tier_margin", "learner_divergence_tol",
                "learner_divergence_k_on", "observer_gain"}


def test_study_keys_are_the_controller_settings_without_the_deadline():
    assert {"q_pos", "q_vel", "q_att", "mpc_dt", "qp_solver", "terminal_radius"} | LEARNER_KEYS \
        == set(reg.STUDY_KEYS)
    cfg = reg.controller_config({"q_pos": 12.0, "q_att": 3.0, "terminal_radius": 0.1})
    assert cfg.mpc.q_diag[:3] == (12.0,) * 3 and cfg.mpc.q_diag[6:8] == (3.0, 3.0)
    assert cfg.mpc.q_diag[3:6] == reg._sections()["mpc"].q_diag[3:6]
    assert cfg.terminal_radius == 0.1
    assert reg.controller_config({}).mpc.qp_solver == "auto"
    assert reg.controller_config({"qp_solver": "piqp"}).mpc.qp_solver == "piqp"
    with pytest.raises(reg.SettingsError, match="must be one of"):
        reg.controller_config({"qp_solver": "osqp"})
    with pytest.raises(reg.SettingsError, match="not a controller setting"):
        reg.controller_config({"sysid": 3})
    with pytest.raises(reg.SettingsError, match="outside"):
        reg.controller_config({"q_pos": -1.0})


def test_a_written_toml_is_read_by_dfav_fc_run_and_by_eval(tmp_path, capsys):
    from dfav_fc.daemon import build_config, resolve_options

    path = tmp_path / "best.toml"
    write_toml(path, {"q_pos": 60.0, "terminal_radius": 0.08}, "learned-dob", "a\nb")
    cfg = build_config(resolve_options(argparse.Namespace(config=str(path))))
    assert cfg.controller_config.kind == "learned-dob"
    assert cfg.controller_config.mpc.q_diag[:3] == (60.0,) * 3
    assert cfg.controller_config.terminal_radius == 0.08
    used, horizon = study_settings(str(path))
    assert used == {"q_pos": 60.0, "terminal_radius": 0.08} and horizon is None
    assert "not used by the study: controller" in capsys.readouterr().err


def test_eval_config_refuses_a_deadline(tmp_path):
    path = tmp_path / "d.toml"
    path.write_text("deadline = 0.02\nhorizon = 30\n")
    with pytest.raises(SystemExit, match="deadline"):
        study_settings(str(path))
    path.write_text("horizon = 30\nq_vel = 5.0\n")
    assert study_settings(str(path)) == ({"q_vel": 5.0}, 30)


def test_run_specs_carry_the_settings_and_the_stack_flies_them():
    from dfav_fc.core.params import VehicleParams
    from ground_tools.study.runner import study_stack

    grid = {"trajectories": ["helix"], "forms": ["feasible"], "cases": [1],
            "controllers": ["cfc"], "seeds": [0], "duration": 3.0, "horizon": 20,
            "solver": "sqp", "fault_time": 5.0, "uncertainty": 0.3, "diverge_m": 10.0,
            "late_from_s": 1.8, "settings": {"terminal_radius": 0.09}}
    (spec,) = build_specs(grid, "none")
    assert spec.settings == (("terminal_radius", 0.09),)
    assert spec.run_id == RunSpec("helix", "feasible", 1, "cfc", 0).run_id  # ids unchanged
    stack = study_stack(spec, VehicleParams())
    assert stack.loop.controller.config.terminal_radius == 0.09
    assert stack.loop.controller.config.kind == "cfc"
    default = study_stack(RunSpec("helix", "feasible", 1, "cfc", 0), VehicleParams())
    assert default.loop.controller.config.terminal_radius == 0.04
    assert settings_pairs({"b": 1, "a": 2}) == (("a", 2), ("b", 1))


def test_sweep_parameters_and_seeds():
    assert parse_param("q_pos=20,40") == SweepParam("q_pos", (20.0, 40.0))
    assert parse_param("terminal-radius=0.02") == SweepParam("terminal_radius", (0.02,))
    assert parse_param("qp_solver=hpipm,piqp") == SweepParam("qp_solver", ("hpipm", "piqp"))
    with pytest.raises(argparse.ArgumentTypeError, match="must be one of"):
        parse_param("qp_solver=osqp")
    for bad, msg in (("sysid=1,2", "not a controller setting"), ("q_pos=-1", "outside"),
                     ("q_pos=1,1", "repeated"), ("q_pos", "KEY=V1"), ("q_pos=x", "convert")):
        with pytest.raises(argparse.ArgumentTypeError, match=msg):
            parse_param(bad)
    assert parse_seed_list(["0"]) == (0,)
    assert parse_seed_list(["0-2", "7,9"]) == (0, 1, 2, 7, 9)
    grid = {"diverge_m": 10.0}
    with pytest.raises(ValueError, match="overlap"):
        SweepConfig((SweepParam("q_pos", (1.0,)),), "cfc", (0, 1), (1, 2), grid)
    with pytest.raises(ValueError, match="at least one"):
        SweepConfig((), "cfc", (0,), (1,), grid)
    sw = SweepConfig((SweepParam("q_pos", (1.0, 2.0)), SweepParam("q_vel", (3.0, 4.0))),
                     "cfc", (0,), (1,), grid, (("q_att", 5.0), ("q_pos", 9.0)))
    assert sw.combinations()[1] == {"q_pos": 1.0, "q_vel": 4.0}
    assert sw.settings({"q_pos": 2.0}) == {"q_att": 5.0, "q_pos": 2.0}


def test_the_objective_counts_a_lost_run_and_ties_go_to_the_first_trial():
    ok = {"diverged": False, "mae": {"xi_x": 0.1, "xi_y": 0.2, "xi_z": 0.3}}
    lost = {"diverged": True, "mae": {"xi_x": 0.0, "xi_y": 0.0, "xi_z": 0.0}}
    assert objective_m([ok, lost], 10.0) == pytest.approx((0.2 + 10.0) / 2)
    rows = [{"trial": 0, "objective_m": 0.5}, {"trial": 1, "objective_m": 0.2},
            {"trial": 2, "objective_m": 0.2}, {"trial": 3, "objective_m": math.nan}]
    assert best_row(rows)["trial"] == 1


def test_loopback_addresses():
    for a in ("local", "127.0.0.1:6379", "localhost:6379", "ray://127.0.0.1:10001",
              "[::1]:6379"):
        assert is_loopback(a), a
    for a in ("10.0.0.5:6379", "head.example:6379", "ray://10.1.2.3:10001"):
        assert not is_loopback(a), a


def test_the_learner_and_observer_settings_reach_the_daemon_and_the_study(tmp_path):
    """One definition (dfav_fc/settings.py) for the daemon's flags and TOML keys, the
    study's --config and the sweep: the learner's windows, tiers and detector, the
    observer's gain."""
    from dfav_fc.daemon import build_config, resolve_options
    from dfav_fc.learner import STACK_LEARNER

    d = reg.defaults()
    assert d["learner_baseline_samples"] == STACK_LEARNER.baseline_samples
    assert d["observer_gain"] == reg._sections()["dob"].gain_1_s
    path = tmp_path / "l.toml"
    path.write_text("learner_baseline_samples = 600\nlearner_divergence_k_on = 3\n"
                    "observer_gain = 5.0\n")
    cfg = build_config(resolve_options(argparse.Namespace(config=str(path))))
    assert cfg.learner_config.baseline_samples == 600
    assert cfg.learner_config.divergence.k_on == 3
    assert cfg.learner_config.recovery_samples == STACK_LEARNER.recovery_samples
    assert cfg.controller_config.dob.gain_1_s == 5.0
    lc = reg.learner_config({"learner_tier_margin": 0.3})
    assert lc.tier_margin == 0.3 and lc.baseline_samples == STACK_LEARNER.baseline_samples
    with pytest.raises(reg.SettingsError, match="outside"):
        reg.learner_config({"learner_baseline_samples": 5})
    with pytest.raises(reg.SettingsError, match="outside"):
        reg.controller_config({"observer_gain": 50.0})
