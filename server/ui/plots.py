"""Intake per day as an SVG bar chart, drawn on the server (no plotting script in the page).

    intake_svg(days, field, unit, title) -> str     days: /v1/intake's `days`, oldest first

Every calendar day from the first to the last is on the axis (a day without meals is an
empty slot, not a missing one); each bar carries its ± 1 sd as an error bar.
"""

from __future__ import annotations

import math
from datetime import date, timedelta
from xml.sax.saxutils import escape

WIDTH, HEIGHT = 720, 300
LEFT, RIGHT, TOP, BOTTOM = 64, 16, 28, 56
MAX_DAYS = 366


def nice_step(span: float, ticks: int = 5) -> float:
    """A round tick step (1, 2 or 5 times a power of ten) giving about `ticks` intervals."""
    if span <= 0 or not math.isfinite(span):
        return 1.0
    raw = span / ticks
    power = 10 ** math.floor(math.log10(raw))
    return next(m * power for m in (1, 2, 5, 10) if m * power >= raw)


def _calendar(days: list[dict]) -> list[tuple[str, dict | None]]:
    by_date = {d["date"]: d for d in days if d.get("date")}
    if not by_date:
        return []
    first, last = date.fromisoformat(min(by_date)), date.fromisoformat(max(by_date))
    n = min((last - first).days + 1, MAX_DAYS)
    dates = [(first + timedelta(days=k)).isoformat() for k in range(n)]
    return [(d, by_date.get(d)) for d in dates]


def intake_svg(days: list[dict], field: str = "energy_kcal", unit: str = "kcal", title: str = "Energy per day") -> str:
    slots = _calendar(days)
    values = [(d or {}).get(field) for _, d in slots]
    sds = [(d or {}).get(f"{field}_sd") for _, d in slots]
    top = max([v + (s or 0.0) for v, s in zip(values, sds) if v is not None] or [0.0])
    step = nice_step(top or 1.0)
    y_max = step * math.ceil((top or 1.0) / step)
    plot_w, plot_h = WIDTH - LEFT - RIGHT, HEIGHT - TOP - BOTTOM

    def y(v: float) -> float:
        return TOP + plot_h * (1.0 - v / y_max)

    described = ", ".join(f"{d}: {round(v)} {unit}" for (d, _), v in zip(slots, values) if v is not None)
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {WIDTH} {HEIGHT}" role="img" '
        f'aria-labelledby="plot-title plot-desc" class="plot">',
        f'<title id="plot-title">{escape(title)} ({escape(unit)})</title>',
        f'<desc id="plot-desc">{escape(described or "no meals in this period")}</desc>',
        f'<text x="{LEFT}" y="{TOP - 10}" class="plot-label">{escape(title)}, {escape(unit)}</text>',
    ]
    ticks = int(round(y_max / step))
    for k in range(ticks + 1):
        v = k * step
        out.append(f'<line x1="{LEFT}" x2="{WIDTH - RIGHT}" y1="{y(v):.1f}" y2="{y(v):.1f}" class="plot-grid"/>')
        out.append(f'<text x="{LEFT - 6}" y="{y(v) + 4:.1f}" text-anchor="end" class="plot-tick">{v:,.0f}</text>')
    if slots:
        slot_w = plot_w / len(slots)
        bar_w = max(2.0, min(40.0, slot_w * 0.7))
        label_every = max(1, math.ceil(len(slots) / 12))
        for k, ((d, _), v, s) in enumerate(zip(slots, values, sds)):
            cx = LEFT + slot_w * (k + 0.5)
            if v is not None:
                out.append(
                    f'<rect x="{cx - bar_w / 2:.1f}" y="{y(v):.1f}" width="{bar_w:.1f}" '
                    f'height="{max(0.0, y(0) - y(v)):.1f}" class="plot-bar"><title>{d}: {v:,.0f} {escape(unit)}'
                    f"{f' ± {s:,.0f}' if s is not None else ''}</title></rect>"
                )
                if s:
                    lo, hi = y(max(0.0, v - s)), y(v + s)
                    out.append(f'<line x1="{cx:.1f}" x2="{cx:.1f}" y1="{lo:.1f}" y2="{hi:.1f}" class="plot-err"/>')
                    for yy in (lo, hi):
                        out.append(
                            f'<line x1="{cx - 4:.1f}" x2="{cx + 4:.1f}" y1="{yy:.1f}" y2="{yy:.1f}" class="plot-err"/>'
                        )
            if k % label_every == 0:
                out.append(
                    f'<text x="{cx:.1f}" y="{HEIGHT - BOTTOM + 16}" text-anchor="middle" class="plot-tick">{d[5:]}</text>'
                )
        out.append(
            f'<text x="{LEFT + plot_w / 2:.1f}" y="{HEIGHT - 12}" text-anchor="middle" class="plot-label">'
            f"day ({escape(slots[0][0][:4])}), bars ± 1 sd</text>"
        )
    out.append(f'<line x1="{LEFT}" x2="{WIDTH - RIGHT}" y1="{y(0):.1f}" y2="{y(0):.1f}" class="plot-axis"/>')
    out.append("</svg>")
    return "\n".join(out)
