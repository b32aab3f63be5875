"""The write forms' controls (relocalize, kidnap, place a beacon), added to the shared
panel (without an API token) or to one signed-in connection's own GUI; their buttons are
wired by :meth:`Actions.wire_writes <web.viewer.actions.Actions.wire_writes>`."""

from __future__ import annotations

from typing import Any

from web.viewer.config import GUI_MAX_HEIGHT_M, GUI_MAX_RADIUS_M


def add_robot_actions(gui: Any, h: dict[str, Any]) -> None:
    """The robot write controls (relocalize, kidnap) of a form.

    Args:
        gui: The viser GUI to add them to: the shared ``server.gui`` or one connection's
            ``client.gui``.
        h: The form's handles by name, filled in here.
    """
    h["reloc_global"] = gui.add_button("relocalize (global)")
    h["reloc_radius"] = gui.add_number(
        "circle radius (m)", 1.0, min=0.05, max=GUI_MAX_RADIUS_M, step=0.05
    )
    h["reloc_circle"] = gui.add_button("relocalize in circle: click floor")
    h["kidnap"] = gui.add_button("kidnap (random pose)")


def add_beacon_form(gui: Any, h: dict[str, Any], beacon_z: float) -> None:
    """The place-beacon fields and button of a form (see :func:`add_robot_actions`).

    Args:
        gui: The viser GUI to add them to.
        h: The form's handles by name, filled in here.
        beacon_z: The mount height shown at first (metres).
    """
    h["beacon_id"] = gui.add_text("id (blank: auto)", "")
    h["beacon_kind"] = gui.add_dropdown("kind", ("ir", "radio"), initial_value="ir")
    h["beacon_radius"] = gui.add_number(
        "radius (m)", 1.0, min=0.05, max=GUI_MAX_RADIUS_M, step=0.05
    )
    h["beacon_z"] = gui.add_number(
        "mount height (m)", beacon_z, min=0.0, max=GUI_MAX_HEIGHT_M, step=0.1
    )
    h["place"] = gui.add_button("place beacon: click floor")
