"""The engaged-flight record (service/flight_record.py): where it lives, and that it never stops the
service. Real files in a temporary directory; the restart it serves is flown in test_service_restart.py."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import pytest

from rangeloc_mav.service.flight_record import FILE_NAME, FlightRecord, record_path


def test_the_record_lives_in_the_state_directory_else_beside_the_tlogs(tmp_path: Path) -> None:
    env = {"STATE_DIRECTORY": f"{tmp_path}/a:{tmp_path}/b"}  # systemd's list: the first is ours
    assert record_path("tlogs", env) == tmp_path / "a" / FILE_NAME
    assert record_path(str(tmp_path), {}) == tmp_path / FILE_NAME
    assert record_path(None, {}) is None


def test_sync_writes_on_engagement_and_removes_on_disarm(tmp_path: Path) -> None:
    path = tmp_path / "state" / FILE_NAME
    rec = FlightRecord(path)
    assert not rec.recorded
    rec.sync(True)
    assert rec.recorded and json.loads(path.read_text())["pid"] == os.getpid()
    assert FlightRecord(path).recorded  # what a restarted service reads
    rec.sync(False)
    assert not rec.recorded and not path.exists() and not FlightRecord(path).recorded
    FlightRecord(None).sync(True)  # no place for it: nothing happens


def test_an_unwritable_place_is_logged_once_and_never_raises(tmp_path: Path,
                                                             caplog: pytest.LogCaptureFixture) -> None:
    """The record's parent is a file, so no directory can be made (a failure root meets too, where a
    read-only directory would not stop it)."""
    (tmp_path / "state").write_text("not a directory")
    rec = FlightRecord(tmp_path / "state" / FILE_NAME)
    with caplog.at_level(logging.ERROR):
        rec.sync(True)
        rec.sync(True)
    assert not rec.recorded and len(caplog.records) == 1 and "may take the flight back" in caplog.text


@pytest.mark.parametrize("tlog_dir", [None, "tlogs"])
def test_a_service_with_no_place_for_the_record_warns_at_start(
        tlog_dir: str | None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    """The real Service, either policy: with no StateDirectory and no tlog_dir, a restart in the air
    could take its flight back, and the user is told so once, at start; with a place for the record,
    nothing is said."""
    from rangeloc_mav.config import AppConfig, from_mapping
    from rangeloc_mav.service.app import Service

    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    monkeypatch.chdir(tmp_path)
    for policy in ("auto_engage", "wait_for_pilot"):
        caplog.clear()
        cfg = from_mapping(AppConfig, {"engagement": {"policy": policy}, "logging": {"tlog_dir": tlog_dir}})
        with caplog.at_level(logging.WARNING, logger="rangeloc_mav"):
            svc = Service(cfg, install_signals=False)
        warned = [r for r in caplog.records if "no engaged-flight record" in r.getMessage()]
        assert len(warned) == (1 if tlog_dir is None else 0), (policy, tlog_dir, caplog.text)
        assert (svc.flight_record.path is not None) == (tlog_dir is not None)
