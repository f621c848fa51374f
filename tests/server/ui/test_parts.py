"""The pure parts of /ui/: session signing, attention flags, the intake plot, the depth picture
and the number formats."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from zoneinfo import ZoneInfo

import cv2
import numpy as np
import pytest

from server.settings import Settings
from server.ui.attention import flags, needs_attention
from server.ui.format import local_time, quantity
from server.ui.images import BAR_H, depth_picture
from server.ui.plots import intake_svg, nice_step
from server.ui.session import SessionSigner, load_key


def test_a_session_reads_back_only_unchanged_and_unexpired():
    signer = SessionSigner(b"s" * 32, 3600)
    value = signer.issue("token-1", now=1000.0)
    session = signer.read(value, now=1001.0)
    assert session.token_id == "token-1" and session.expires_at == 4600.0
    assert signer.read(value, now=4600.0) is None
    assert SessionSigner(b"t" * 32, 3600).read(value, now=1001.0) is None
    payload, mac = value.split(".")
    assert signer.read(payload[:-1] + ("A" if payload[-1] != "A" else "B") + "." + mac, now=1001.0) is None
    # Each sign-in is its own session, with its own CSRF token.
    other = signer.read(signer.issue("token-1", now=1000.0), now=1001.0)
    assert signer.csrf(other) != signer.csrf(session) and len(signer.csrf(session)) >= 40
    with pytest.raises(ValueError):
        SessionSigner(b"short", 3600)


def test_the_key_is_made_once_per_data_dir_unless_configured(tmp_path):
    made = load_key(Settings(data_dir=tmp_path))
    assert len(made) >= 48 and load_key(Settings(data_dir=tmp_path)) == made
    assert (tmp_path / "ui-secret.key").stat().st_mode & 0o077 == 0
    assert load_key(Settings(data_dir=tmp_path, ui_secret="x" * 32)) == b"x" * 32


def _capture(items, status="done", quality=None):
    return {"status": status, "result": {"items": items, "quality": quality or {"warnings": []}}, "error": None}


def test_attention_flags_put_the_serious_ones_first():
    assert (
        flags({"status": "failed", "error": {"code": "x", "message": "no depth"}, "result": None})[0].kind == "failed"
    )
    items = [
        {"label": "rice", "score": 0.9, "volume_ml": 10.0, "warnings": ["some note"]},
        {"label": "egg", "score": 0.3, "volume_ml": 10.0, "warnings": []},
        {
            "label": "fries",
            "score": None,
            "volume_ml": 5.0,
            "warnings": ["30% of the item is outside the depth image: x"],
        },
        {"label": "cup", "score": 0.1, "volume_ml": None, "mass_g": None, "is_food": False, "warnings": []},
    ]
    got = flags(_capture(items, quality={"stability": 0.2, "warnings": ["plate not found"]}))
    assert [f.kind for f in got] == ["low_confidence", "outside_depth", "unstable_depth", "note", "note"]
    assert needs_attention(_capture(items))
    calm = _capture([{"label": "rice", "score": 0.9, "volume_ml": 10.0, "warnings": ["some note"]}])
    assert not needs_attention(calm) and [f.kind for f in flags(calm)] == ["note"]
    corrected = _capture([{"label": "egg", "score": 0.3, "volume_ml": 1.0, "food_source": "corrected", "warnings": []}])
    assert not needs_attention(corrected)  # a researcher has named it: nothing left to check
    assert not needs_attention({"status": "queued", "result": None, "error": None})


def test_the_intake_plot_has_a_slot_per_calendar_day_and_error_bars():
    days = [
        {"date": "2026-12-07", "energy_kcal": 1800.0, "energy_kcal_sd": 120.0},
        {"date": "2026-12-09", "energy_kcal": 2100.0, "energy_kcal_sd": 150.0},
    ]
    svg = ET.fromstring(intake_svg(days))
    ns = "{http://www.w3.org/2000/svg}"
    bars = svg.findall(f"{ns}rect")
    assert len(bars) == 2
    heights = [float(b.get("height")) for b in bars]
    assert heights[1] / heights[0] == pytest.approx(2100 / 1800, rel=1e-3)  # bars share one zero
    labels = [t.text for t in svg.findall(f"{ns}text")]
    assert {"12-07", "12-08", "12-09"} <= set(labels)  # the empty day keeps its slot
    assert svg.find(f"{ns}title").text == "Energy per day (kcal)"
    assert len(svg.findall(f"{ns}line[@class='plot-err']")) == 6  # a bar and two caps per day
    assert ET.fromstring(intake_svg([])).find(f"{ns}desc").text == "no meals in this period"
    assert [nice_step(s) for s in (9.0, 2300.0, 0.7)] == [2.0, 500.0, 0.2]


def test_the_depth_picture_puts_near_and_far_at_the_ends_and_no_depth_black():
    depth_mm = np.full((90, 160), 400, dtype=np.uint16)
    depth_mm[30:60, 60:100] = 350
    depth_mm[:5, :5] = 0
    png = cv2.imencode(".png", depth_mm)[1].tobytes()
    picture = cv2.imdecode(np.frombuffer(depth_picture(png), np.uint8), cv2.IMREAD_COLOR)
    assert picture.shape == (90 * 4 + BAR_H, 640, 3)  # scaled up 4x to 640 px, plus the scale bar
    near, far, missing = picture[45 * 4, 80 * 4], picture[80 * 4, 10 * 4], picture[0, 0]
    assert near[2] > near[0] and far[0] > far[2]  # near red (BGR), far blue
    assert missing.tolist() == [0, 0, 0]


def test_figures_carry_units_and_times_the_study_zone():
    assert quantity(212.4, "mL", 15.6) == "212 ± 16\u00a0mL"
    assert quantity(None, "g") == "–" and quantity(1.234, "g/mL", None, 2) == "1.23\u00a0g/mL"
    assert local_time("2026-07-01T10:00:00+00:00", ZoneInfo("Europe/Berlin")) == "2026-07-01 12:00 CEST"
