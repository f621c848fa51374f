"""`foodvol token create`: the token alone on stdout, usable, stored as a hash."""

from __future__ import annotations

from server.auth import authenticate
from server.cli import main
from server.db.session import make_engine, make_session_factory
from server.settings import Settings


def test_token_create_prints_only_the_token(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("FOODVOL_DATA_DIR", str(tmp_path))
    assert main(["token", "create", "--role", "device", "--device", "phone-7", "--study", "s-9"]) == 0
    out = capsys.readouterr().out
    assert out.endswith("\n") and out.count("\n") == 1
    token = out.strip()
    engine = make_engine(Settings(data_dir=tmp_path).resolved_database_url())
    with make_session_factory(engine)() as session:
        principal = authenticate(session, f"Bearer {token}")
    engine.dispose()
    assert (principal.role, principal.device_id, principal.study_id) == ("device", "phone-7", "s-9")


def test_token_create_explains_a_missing_scope(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("FOODVOL_DATA_DIR", str(tmp_path))
    assert main(["token", "create", "--role", "researcher"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "--study" in captured.err


def test_demo_drives_a_real_server(tmp_path, capsys):
    """`foodvol demo` end to end with one capture: uvicorn on loopback, the simulator's client,
    the items table, the per-food accuracy tables with their plots, and an overlay PNG."""
    out_dir = tmp_path / "demo"
    # With the true masks every item is matched to its truth, so the tables and plots exist.
    assert main(["demo", "--n", "1", "--masks", "--data-dir", str(out_dir)]) == 0
    out = capsys.readouterr().out
    assert "volume_ml" in out and "true_ml" in out and "MAPE %" in out and "overlay of capture" in out
    assert (out_dir / "plots" / "volume_estimate_vs_truth.png").read_bytes()[:4] == b"\x89PNG"
    assert (out_dir / "overlay.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # A second run starts afresh in the directory the first one created, here through the
    # shipped segmenter (no masks uploaded).
    assert main(["demo", "--n", "1", "--data-dir", str(out_dir)]) == 0
    out = capsys.readouterr().out
    assert "segmenter" in out and "overlay of capture" in out


def test_worker_processes_what_the_server_queued(tmp_path, monkeypatch):
    """Server with in-process processing off answers 202; `foodvol worker --once` on the same
    data dir finishes the capture."""
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.auth import create_token
    from tests.server.synthetic import make_box_capture

    monkeypatch.setenv("FOODVOL_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("FOODVOL_PROCESS_INLINE", "false")
    monkeypatch.setenv("FOODVOL_MODEL_PATH", str(tmp_path / "none.onnx"))
    app = create_app()
    with TestClient(app) as client:
        with app.state.session_factory() as s:
            headers = {"Authorization": f"Bearer {create_token(s, 'device', study_id='s-1', device_id='dev-1')}"}
        r = client.post("/v1/captures", files=make_box_capture(50).multipart(), headers=headers)
        assert r.status_code == 202
        assert main(["worker", "--once"]) == 0
        assert client.get(f"/v1/captures/{r.json()['id']}", headers=headers).json()["status"] == "done"


def test_device_tokens_need_a_study_and_tokens_can_end(tmp_path, capsys, monkeypatch):
    """`token create` refuses a device token without --study; `--expires-in` sets an expiry;
    `token list` shows working tokens (never the token), `token revoke` ends one at once."""
    from core.errors import Unauthorized

    monkeypatch.setenv("FOODVOL_DATA_DIR", str(tmp_path))
    assert main(["token", "create", "--role", "device", "--device", "phone-7"]) == 2
    assert "--study" in capsys.readouterr().err
    assert main(["token", "create", "--role", "researcher", "--study", "s-9", "--expires-in", "12h"]) == 0
    token = capsys.readouterr().out.strip()
    assert main(["token", "list"]) == 0
    listing = capsys.readouterr().out.splitlines()
    assert len(listing) == 2 and token not in "\n".join(listing)
    token_id, role, study, _, _, expires, state = listing[1].split("\t")
    assert (role, study, state) == ("researcher", "s-9", "active") and expires != "-"
    assert main(["token", "revoke", token_id]) == 0
    capsys.readouterr()
    engine = make_engine(Settings(data_dir=tmp_path).resolved_database_url())
    with make_session_factory(engine)() as session:
        try:
            authenticate(session, f"Bearer {token}")
            raise AssertionError("a revoked token was accepted")
        except Unauthorized as exc:
            assert "revoked" in exc.message
    engine.dispose()
    assert main(["token", "list"]) == 0 and token_id not in capsys.readouterr().out
    assert main(["token", "list", "--all"]) == 0 and "revoked" in capsys.readouterr().out
    assert main(["token", "revoke", "no-such-id"]) == 2
