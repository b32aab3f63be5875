"""The GUI panel's HTML: the status table of the robots and the mapping sessions, and the
line that says what the last action did (pure functions: strings in, HTML out)."""

from __future__ import annotations

import html
import math
from collections.abc import Sequence

import numpy as np

from server.core.modes import AMBIGUOUS_WEIGHT, Mode
from server.service.session import MappingSnapshot
from web import geometry as geo
from web.viewer.config import CONFIRMED_COLOUR, TENTATIVE_COLOUR


def _rgb(colour: geo.RGB) -> str:
    return f"rgb({colour[0]},{colour[1]},{colour[2]})"


def health_text(health: str, modes: Sequence[Mode]) -> str:
    """A robot's health in words: ``"ambiguous: 2 modes"`` while ambiguous (the modes
    that weigh at least :data:`~server.core.modes.AMBIGUOUS_WEIGHT`, the ones that make it
    so), else the health itself."""
    if health != "ambiguous":
        return health
    n = sum(1 for m in modes if m.weight >= AMBIGUOUS_WEIGHT)
    return f"ambiguous: {n} modes"


def status_row(
    robot_id: str,
    colour: geo.RGB,
    health: str,
    online: bool,
    std: float,
    n_particles: int,
    modes: Sequence[Mode] = (),
) -> str:
    """One robot's row of the status table (HTML; ids are ``[A-Za-z0-9_-]``); ``modes``
    are its belief's (for the count of an ambiguous one)."""
    hc = _rgb(geo.HEALTH_COLOURS.get(health, (200, 200, 200)))
    state = health_text(health, modes) + ("" if online else " (offline)")
    return (
        f'<tr><td><span style="color:{_rgb(colour)}">&#9632;</span> <b>{html.escape(robot_id)}'
        f'</b></td><td style="color:{hc}">&#9679; {html.escape(state)}</td>'
        f'<td style="text-align:right">{std:.2f} m</td>'
        f'<td style="text-align:right">{n_particles}</td></tr>'
    )


def mapping_row(robot_id: str, map_id: str, mapping: MappingSnapshot | None) -> str:
    """One mapping session's row: robot → map, frames, confirmed + tentative landmarks,
    the EKF's position σ."""
    if mapping is None:
        frames, confirmed, tentative, std = "0", "0", "0", "–"
    else:
        n_conf = int(np.count_nonzero(mapping.landmarks.confirmed))
        frames, confirmed = str(mapping.frames), str(n_conf)
        tentative = str(len(mapping.landmarks) - n_conf)
        c = np.asarray(mapping.pose_cov)
        std = f"{math.sqrt(max(0.0, float(c[0, 0] + c[1, 1]))):.2f} m"
    return (
        f"<tr><td><b>{html.escape(robot_id)}</b> &#8594; {html.escape(map_id)}</td>"
        f'<td style="text-align:right">{frames}</td>'
        f'<td style="text-align:right"><span style="color:{_rgb(CONFIRMED_COLOUR)}">'
        f'{confirmed}</span> + <span style="color:{_rgb(TENTATIVE_COLOUR)}">{tentative}</span>'
        f'</td><td style="text-align:right">{std}</td></tr>'
    )


def status_html(
    rows: list[str],
    map_id: str | None,
    n_beacons: int,
    seconds_ago: float,
    mapping_rows: list[str] | None = None,
) -> str:
    """The status panel: the robots' health table, the running mapping sessions, the map
    and the history position."""
    style = "width:100%;border-collapse:collapse;font-size:0.85em;line-height:1.6"
    parts = ['<div style="padding:0 0.3em">']
    if rows:
        parts.append(
            f'<table style="{style}"><tr style="opacity:0.65"><th align="left">robot</th>'
            '<th align="left">health</th><th align="right">σ xy</th>'
            '<th align="right">particles</th></tr>' + "".join(rows) + "</table>"
        )
    else:
        parts.append('<p style="opacity:0.7;margin:0.3em 0">waiting for robots…</p>')
    if mapping_rows:
        parts.append(
            f'<table style="{style}"><tr style="opacity:0.65"><th align="left">mapping</th>'
            '<th align="right">frames</th><th align="right">landmarks</th>'
            '<th align="right">σ xy</th></tr>' + "".join(mapping_rows) + "</table>"
        )
    if map_id is not None:
        parts.append(
            f'<p style="font-size:0.85em;opacity:0.8;margin:0.3em 0">map <b>'
            f"{html.escape(map_id)}</b>, {n_beacons} beacons</p>"
        )
    if seconds_ago > 0:
        parts.append(
            '<p style="font-size:0.85em;color:rgb(255,193,7);margin:0.3em 0">'
            f"&#9194; showing {seconds_ago:g} s ago (0 = live)</p>"
        )
    parts.append("</div>")
    return "".join(parts)


def action_html(ok: bool, message: str) -> str:
    colour = "rgb(102,187,106)" if ok else "rgb(239,83,80)"
    mark = "&#10004;" if ok else "&#9888;"
    return (
        f'<p style="font-size:0.85em;margin:0.2em 0.3em;color:{colour}">{mark} '
        f"{html.escape(message)}</p>"
    )
