"""One registry of settings (dfav_fc/settings.py): flags, TOML keys, PARAMs and docs agree."""

import argparse
from pathlib import Path

import pytest

from dfav_fc import settings
from dfav_fc.core.modes import CommanderConfig
from dfav_fc.daemon import Daemon, DaemonConfigError, add_arguments, build_config, resolve_options

DOCS = Path(__file__).resolve().parents[1] / "docs" / "interfaces.md"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p


def test_docs_table_is_generated_from_the_registry():
    text = DOCS.read_text()
    i, j = text.index(settings.DOCS_BEGIN), text.index(settings.DOCS_END)
    assert text[i + len(settings.DOCS_BEGIN):j].strip() == settings.markdown_table().strip(), \
        "run: python -m dfav_fc.settings --write docs/interfaces.md"


def test_defaults_come_from_the_config_dataclasses():
    opts = resolve_options(parser().parse_args([]))
    cc = CommanderConfig()
    assert opts["offboard_timeout"] == cc.offboard_timeout_s
    assert opts["geofence_altitude"] == cc.envelope.max_altitude_m
    cfg = build_config(opts)
    assert cfg.commander == cc and cfg.controller == "learned-dob" and cfg.apply_models


def test_every_setting_is_a_toml_key_and_a_flag_including_bus_and_learner(tmp_path):
    toml = tmp_path / "fc.toml"
    toml.write_text('learner = "off"\nbus = false\nvehicle-id = "v7"\n'
                    'learned_models = "shadow"\nadopt_from = "dfav2,dfav3"\nq_pos = 30.0\n'
                    'deadline = 0.02\nrate = 25\n')
    opts = resolve_options(parser().parse_args(["--config", str(toml), "--rate", "50"]))
    assert opts["learner"] == "off" and opts["bus"] is False and opts["vehicle_id"] == "v7"
    assert opts["adopt_from"] == ("dfav2", "dfav3") and opts["rate"] == 50.0   # CLI wins
    cfg = build_config(opts)
    assert not cfg.apply_models                       # the file's shadow over the default
    assert cfg.controller_config.mpc.q_diag[:3] == (30.0, 30.0, 30.0)
    assert cfg.controller_config.deadline_s == 0.02
    for s in settings.SETTINGS:
        assert s.flag in parser().format_help(), s.key
    toml.write_text('learner = "sometimes"\n')
    with pytest.raises(DaemonConfigError, match="learner"):
        resolve_options(parser().parse_args(["--config", str(toml)]))


def test_param_table_is_generated_and_in_flight_params_apply():
    cfg = build_config(resolve_options(parser().parse_args(["--takeoff-alt", "4.0"])))
    d = Daemon(cfg)
    defs = {p.name: p for p in d._param_defs()}
    assert set(defs) == set(settings.BY_PARAM)
    assert defs["MIS_TAKEOFF_ALT"].default == 4.0 and not defs["MIS_TAKEOFF_ALT"].read_only
    assert defs["DFAV_HORIZON"].read_only and defs["DFAV_CTRL_KIND"].default == 3.0
    assert defs["DFAV_DEADLINE"].unit == "ms" and defs["DFAV_DEADLINE"].max == 100.0
    assert d._apply_param("COM_OF_LOSS_T", 2.5) == ""
    assert d.commander.config.offboard_timeout_s == 2.5
    assert "cannot be changed" in d._apply_param("DFAV_HORIZON", 10)
