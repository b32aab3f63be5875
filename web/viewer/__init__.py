"""The live 3D web viewer (viser): the map, the beacons and every robot's filter, in a browser.

``Viewer(service).start()`` serves the viewer at ``http://<host>:<port>`` (default
``127.0.0.1:8081``). What it shows, in the world frame with z up (metres):

* the map: landmarks as points at their stored height (0.5 m where unknown), the room
  outline and a floor grid;
* beacons: the scope disc on the floor and a marker where mounted, amber for IR and
  violet for radio, lit (bright) while some robot has detected them within the last
  ``lit_s`` seconds, each labelled with its id;
* per robot, in its own colour: the particle cloud (shaded by local density), short
  heading arrows for a subsample (or, the paper's Fig. 8 view, heading as height), the
  estimated pose with its 2σ ellipse and path, the true pose and path when the robot's
  simulator publishes ``truth``, and the health in the GUI panel;
* per running mapping session (``POST /api/v1/mapping``), the map as it grows: the EKF's
  landmark estimates (confirmed green, tentative orange) at the default landmark height,
  their 2σ ellipses on the floor (the ``mapping_ellipses`` largest), and the EKF's robot
  pose, 2σ ellipse and path (yellow); the sessions are listed in the GUI panel. Once a
  session finishes, the map it saved is the one shown (in the map selector's auto mode).

GUI: layer toggles (the mapping layer among them), a robot selector (the camera can
follow it), relocalize (global, or in a circle around a clicked floor point), kidnap (a
``RobotCommand`` to a simulated robot, over the bus), place a beacon by clicking the
floor (through :meth:`LocalizationService.create_beacon`, the REST API's code path), and
a history slider that shows the state up to ``history_s`` seconds back while the run
goes on.

Access (:mod:`web.auth`). A websocket whose ``Origin`` is not allowed (``origins``;
default: the viewer's own address and its loopback names) is closed before it gets the
scene or is read. With the API token (``api_token``), the shared panel has only the read
controls (view, layers, robot selector, history); each browser connection signs in with
the token in its own "Sign in" folder and then gets its own write controls (relocalize,
kidnap, place beacon), and every write handler and armed floor click checks the calling
connection server-side. The writes go through the service calls of their REST twins
(``relocalize``, ``create_beacon``), which check the values; a refusal is shown to the
connection with the service's message.

Threads. :meth:`Viewer.on_snapshot` is the service listener: it runs on a filter worker
and only stores the snapshot (O(1), under a short lock). A render thread at
``render_hz`` reads the newest state and updates the viser scene nodes in place; it
idles while no browser is connected (a connecting browser gets the current state within
one period). GUI callbacks run on viser's thread pool; they set state and call the
service, never touch scene nodes.

Layout (one module per part, as viser splits its server into a scene and a GUI API). The
parts never see the viewer or each other: each is handed what it needs (the stage it
draws on, the view-state record, the config, the history, the service's reads, the
command port, a sibling's answer as a callable), and no part imports :mod:`web.viewer.app`.

* :mod:`web.viewer.app`: :class:`Viewer`, the lifecycle and the render loop; it owns the
  viser server and the render thread, takes the inputs and composes the parts below;
* :mod:`web.viewer.state`: :class:`ViewState`, the view-state record (layers, selection,
  history position, the map on show, form values, the armed click) with its own lock;
* :mod:`web.viewer.commands`: the command port, the viewer's only writes (relocalize,
  here or forwarded to the owner; kidnap over the bus; place a beacon);
* :mod:`web.viewer.map_scene`: the map (grid, room, landmarks, beacons), which map is on
  show and the map selector's options;
* :mod:`web.viewer.robot_scene`: the robots (particles, pose, paths, truth; the other
  instances' robots from the fleet directory);
* :mod:`web.viewer.mapping_scene`: the running mapping sessions;
* :mod:`web.viewer.panel` and :mod:`web.viewer.status`: the shared GUI panel and its
  HTML; :mod:`web.viewer.forms`: the write forms' controls; :mod:`web.viewer.camera`:
  the home view and following a robot;
* :mod:`web.viewer.actions`: the write actions, and the one authenticated path from a
  browser to them;
* :mod:`web.viewer.config` and :mod:`web.viewer.base`: the tunables and constants, and
  the stage the parts draw on.
"""

from web.viewer.actions import floor_point
from web.viewer.app import Viewer
from web.viewer.commands import CommandFailed, Commands, NoBus, ServiceCommands
from web.viewer.config import (
    AUTO_MAP,
    CONFIRMED_COLOUR,
    EKF_POSE_COLOUR,
    GUI_MAX_HEIGHT_M,
    GUI_MAX_RADIUS_M,
    HEADING_MODES,
    LAYERS,
    MAPPED_MAP_WAIT_S,
    NO_ROBOT,
    READ_ONLY,
    TENTATIVE_COLOUR,
    ActionResult,
    ClickAction,
    HeadingMode,
    ViewerConfig,
)
from web.viewer.state import ViewState
from web.viewer.status import action_html, mapping_row, status_html, status_row

__all__ = [
    "AUTO_MAP",
    "CONFIRMED_COLOUR",
    "EKF_POSE_COLOUR",
    "GUI_MAX_HEIGHT_M",
    "GUI_MAX_RADIUS_M",
    "HEADING_MODES",
    "LAYERS",
    "MAPPED_MAP_WAIT_S",
    "NO_ROBOT",
    "READ_ONLY",
    "TENTATIVE_COLOUR",
    "ActionResult",
    "ClickAction",
    "CommandFailed",
    "Commands",
    "HeadingMode",
    "NoBus",
    "ServiceCommands",
    "ViewState",
    "Viewer",
    "ViewerConfig",
    "action_html",
    "floor_point",
    "mapping_row",
    "status_html",
    "status_row",
]
