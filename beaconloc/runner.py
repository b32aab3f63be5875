"""``beaconloc server``: the localization server process.

One process: the SQLite store, the filter workers, a Zenoh session (client mode; it
waits for the router if the router is not up yet, and the REST API answers meanwhile,
with ``/readyz`` at 503 until the bus is connected), and the REST API under uvicorn.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from server.settings import Settings, service_config

if TYPE_CHECKING:
    from types import FrameType

    import uvicorn

    from server.bus.bridge import BusBridge
    from server.bus.forward import BusFleet
    from server.bus.map_events import MapEvents
    from server.bus.ros2 import Ros2Adapter
    from server.bus.zenoh_bus import ZenohBus
    from server.protocol.cluster_auth import ClusterKey
    from server.service.fleet import FleetHandle
    from server.service.service import LocalizationService
    from web.viewer import Viewer

log = logging.getLogger("beaconloc.server")
SHUTDOWN_GRACE_S = 2
"""Seconds that requests in flight get to finish after SIGTERM (the whole stop takes < 5 s)."""
SHUTDOWN_DEADLINE_S = 4.0
"""After SIGTERM/SIGINT the process exits by this time at the latest, even if a request's
thread is still busy (uvicorn cannot cancel one) or closing takes longer: SQLite keeps a
write that has not committed out of the file whole, and nothing acknowledged is lost."""


class BusHolder:
    """Opens the Zenoh bus in the background and wires it to the service once open (and
    ``fleet`` to the cluster: the other instances' robots and command forwarding); then
    calls ``on_connect(bus)`` (the viewer subscribes there)."""

    def __init__(
        self,
        settings: Settings,
        service: LocalizationService,
        on_connect: Callable[[ZenohBus], None] | None = None,
        fleet: FleetHandle | None = None,
    ) -> None:
        self.settings = settings
        self.service = service
        self.on_connect = on_connect
        self.fleet = fleet
        self.bus: ZenohBus | None = None
        self.bridge: BusBridge | None = None
        self.bus_fleet: BusFleet | None = None
        self.map_events: MapEvents | None = None
        self.ros2: Ros2Adapter | None = None
        self.error: str | None = None
        self.ros2_error: str | None = None
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._open, name="beaconloc-bus", daemon=True)
        self._thread.start()

    def _open(self) -> None:
        from server.api.robots import execute_command
        from server.bus.bridge import BusBridge
        from server.bus.forward import BusFleet
        from server.bus.map_events import MapEvents
        from server.bus.zenoh_bus import TlsFiles, ZenohBus
        from server.protocol.keys import Keys

        st = self.settings
        tls = None
        if st.zenoh_tls_root_ca or st.zenoh_tls_cert or st.zenoh_tls_key:
            tls = TlsFiles(
                root_ca=st.zenoh_tls_root_ca, cert=st.zenoh_tls_cert, key=st.zenoh_tls_key
            )
        try:
            bus = ZenohBus.open(
                connect=list(st.zenoh_connect),
                tls=tls,
                max_payload_bytes=st.zenoh_max_payload_bytes,
            )
        except Exception as err:  # a bad endpoint string, say
            self.error = str(err)
            log.error("cannot open the Zenoh session: %s", err)
            return
        if self._closed.is_set():
            bus.close()
            return
        self.bus = bus
        auth = cluster_key(st)
        self.bridge = BusBridge(
            bus,
            self.service,
            keys=Keys(self.settings.key_prefix),
            instance=self.settings.instance,
            cluster=self.settings.cluster,
            per_robot=self.settings.shard_subscriptions == "per_robot",
            auth=auth,
            trusted=st.trusted_bus,
        )
        service = self.service
        self.bus_fleet = BusFleet(
            bus,
            self.bridge.keys,
            self.bridge.shards,
            lambda rid, op, body: execute_command(service, rid, op, body),
            forget_after_s=st.forget_after_s,
            auth=auth,  # commands and replies signed and checked with the cluster key
        )
        if self.fleet is not None:
            self.fleet.attach(self.bus_fleet)
        self.map_events = MapEvents(  # map writes announced to, and applied from, the cluster
            bus,
            self.service.catalogue,
            keys=Keys(self.settings.key_prefix),
            cluster=self.settings.cluster,
            instance=self.settings.instance,
            auth=auth,
        )
        if ros2_enabled(st):  # ROS 2 robots (rmw_zenoh) on the same bus
            try:
                self.ros2 = _ros2_adapter(st, self.service, bus, self.bridge)
            except Exception as err:  # e.g. the beaconloc_msgs files are missing
                self.ros2_error = f"the ROS 2 adapter did not start: {err}"
                log.exception("the ROS 2 adapter did not start")
        if self.on_connect is not None:
            try:
                self.on_connect(bus)
            except Exception:
                log.exception("the bus hook failed")
        log.info("connected to zenoh at %s", ", ".join(self.settings.zenoh_connect))

    @property
    def connected(self) -> bool:
        return self.bridge is not None

    def ros2_adapter(self) -> Ros2Adapter | str:
        """The ROS 2 adapter, or why there is none (for the REST routes' 409)."""
        from server.api.ros2 import ADAPTER_OFF

        if self.ros2 is not None:
            return self.ros2
        if not ros2_enabled(self.settings):
            return ADAPTER_OFF
        if self.ros2_error is not None:
            return self.ros2_error
        return "the ROS 2 adapter is not running yet: the bus is not connected"

    def metrics(self) -> dict[str, float]:
        """The forwarded-command counters, the cluster's (members counted, members and pose
        reports refused) and the map events' counters (``beaconloc_map_events_<name>``),
        for ``/metrics`` (none before the bus)."""
        out = {} if self.bus_fleet is None else dict(self.bus_fleet.metrics())
        if self.bridge is not None:
            shards = self.bridge.shards
            out["cluster_members"] = float(len(shards.members()))
            out["cluster_members_refused"] = float(shards.refused_members)
            out["pose_reports_refused"] = float(shards.refused_reports)
        events = self.map_events
        counts = {} if events is None else events.counts.as_dict()
        out.update({f"map_events_{name}": float(n) for name, n in counts.items()})
        return out

    def close(self) -> None:
        self._closed.set()
        if self.fleet is not None:
            self.fleet.detach()
        if self.bus_fleet is not None:
            self.bus_fleet.close()
        if self.ros2 is not None:
            self.ros2.close()
        if self.map_events is not None:
            self.map_events.close()
        if self.bridge is not None:
            self.bridge.close()
        if self.bus is not None:
            self.bus.close()


def ros2_enabled(st: Settings) -> bool:
    """Whether the server runs the ROS 2 adapter (``BEACONLOC_ROS2``; unset: when
    ``BEACONLOC_ROS2_NAMESPACES`` names robots)."""
    return bool(st.ros2_namespaces) if st.ros2 is None else st.ros2


def ros2_node_name(st: Settings) -> str:
    """The ROS node name of this server: ``BEACONLOC_ROS2_NODE_NAME`` if set; else
    ``beaconloc`` for a server whose ``BEACONLOC_INSTANCE`` is not set (alone), and
    ``beaconloc_<instance>`` (sanitized) for a shard, one whose instance is named."""
    from server.bus.ros2 import node_name_of

    return node_name_of(
        st.instance if "instance" in st.model_fields_set else None, st.ros2_node_name
    )


def _ros2_adapter(
    st: Settings, service: LocalizationService, bus: ZenohBus, bridge: BusBridge | None = None
) -> Ros2Adapter:
    """The ROS 2 adapter of ``st.ros2_namespaces`` on ``bus``; with ``bridge``, it serves
    only the robots the bridge's instance owns (shards), as node ``/beaconloc`` alone or
    ``/beaconloc_<instance>`` when ``st.instance`` is set (``st.ros2_node_name`` over
    both)."""
    from server.bus.ros2 import Ros2Adapter, Ros2Config

    config = Ros2Config(
        namespaces=tuple(st.ros2_namespaces),
        domain_id=st.ros2_domain,
        node_name=ros2_node_name(st),
        map_frame=st.ros2_map_frame,
        odom_frame=st.ros2_odom_frame,
        base_frame=st.ros2_base_frame,
        tf_topic=st.ros2_tf_topic,
        transform_tolerance=st.ros2_transform_tolerance,
        tf_rate_hz=st.ros2_tf_rate,
    )
    adapter = Ros2Adapter(bus, service, config, zid=bus.zid, ownership=bridge)
    log.info(
        "ROS 2 (rmw_zenoh, domain %d, node /%s): robots %s; served here: %s",
        st.ros2_domain,
        config.node_name,
        ", ".join(adapter.namespaces.values()) or "none yet (add them through REST)",
        ", ".join(adapter.robot_ids) or "none",
    )
    return adapter


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", help="REST bind address (BEACONLOC_HTTP_HOST)")
    p.add_argument("--port", type=int, help="REST port (BEACONLOC_HTTP_PORT)")
    p.add_argument("--db", help="SQLite file (BEACONLOC_DB_PATH)")
    p.add_argument(
        "--connect",
        action="append",
        help="Zenoh router endpoint, repeatable (BEACONLOC_ZENOH_CONNECT)",
    )
    p.add_argument("--default-map", help="map new robots localize on (BEACONLOC_DEFAULT_MAP)")
    p.add_argument("--particles", type=int, help="particles per robot (BEACONLOC_PARTICLES)")
    p.add_argument("--strategy", choices=["none", "paper", "full"], help="(BEACONLOC_STRATEGY)")
    p.add_argument("--workers", type=int, help="filter worker threads (BEACONLOC_WORKERS)")


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    pairs = {
        "http_host": args.host,
        "http_port": args.port,
        "db_path": args.db,
        "zenoh_connect": args.connect,
        "default_map": args.default_map,
        "particles": args.particles,
        "strategy": args.strategy,
        "workers": args.workers,
    }
    return {k: v for k, v in pairs.items() if v is not None}


def run(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from server.api.app import create_app
    from server.service.fleet import FleetHandle, robots_on
    from server.service.service import LocalizationService
    from server.store.base import StoreError
    from server.store.factory import describe_store, open_store

    try:
        settings = Settings.load(**_overrides(args))
    except (ValidationError, ValueError, OSError) as err:
        print(f"error: bad settings: {err}")
        return 2
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    refused = check_cluster_settings(settings)
    if refused is not None:
        print(f"error: {refused}", file=sys.stderr, flush=True)
        return 2
    if cluster_key(settings) is None and settings.trusted_bus:
        log.warning("BEACONLOC_TRUSTED_BUS: the cluster's own messages are not authenticated")
    try:  # SQLite's owner lock: a second server on that file stops here
        store = open_store(settings)  # BEACONLOC_DB_URL (PostgreSQL) over BEACONLOC_DB_PATH
    except StoreError as err:
        print(f"error: {err}", file=sys.stderr, flush=True)
        return 1
    service = LocalizationService(store, service_config(settings))
    service.start()
    fleet = FleetHandle()  # local until the bus connects
    # A map in use on another instance is refused a delete without force, as one in use here.
    service.catalogue.set_users_elsewhere(lambda map_id: robots_on(fleet, map_id))
    viewer = _start_viewer(settings, service, fleet)
    holder = BusHolder(settings, service, None if viewer is None else viewer.connect_bus, fleet)
    token = api_token(settings)
    if token is None:
        log.warning("BEACONLOC_API_TOKEN is not set: mutating REST calls are open")
    app = create_app(
        service,
        bus_connected=lambda: holder.connected,
        extra_metrics=holder.metrics,
        api_token=token,
        protect_reads=settings.protect_reads,
        cors_origins=settings.cors_origins,
        max_body_bytes=settings.max_body_bytes,
        ros2=holder.ros2_adapter,
        fleet=fleet,
    )
    config = uvicorn.Config(
        app,
        host=settings.http_host,
        port=settings.http_port,
        log_level="warning",
        access_log=False,
        # On SIGTERM/SIGINT, requests in flight get this long to finish before uvicorn
        # cancels them; a store write already started still commits whole (the store
        # closes after it), one not yet started never begins.
        timeout_graceful_shutdown=SHUTDOWN_GRACE_S,
    )
    server = _make_server(config)
    print(
        f"beaconloc server: REST http://{settings.http_host}:{settings.http_port}/api/v1 "
        f"(docs at /docs), db {describe_store(settings)}, "
        f"zenoh {', '.join(settings.zenoh_connect)}",
        flush=True,
    )
    if viewer is not None:
        access = (
            "read-only until a browser signs in with the API token"
            if viewer.auth.required
            else "open: no API token"
        )
        print(f"beaconloc server: 3D viewer {viewer.url} ({access})", flush=True)
    previous = signal.signal(signal.SIGTERM, _terminated)
    try:
        server.run()
    except _Terminated:
        log.info("SIGTERM: the REST server stopped")
    finally:
        signal.signal(signal.SIGTERM, previous)
        if viewer is not None:
            viewer.stop()
        holder.close()
        service.stop()
        store.close()  # after the write in progress, if any, has committed
        log.info("stopped: viewer, bus, workers and store closed")
    return 0


def _make_server(config: uvicorn.Config) -> uvicorn.Server:
    """uvicorn's server, with a deadline on the whole stop once a signal has arrived."""
    import uvicorn

    class Server(uvicorn.Server):
        deadline: threading.Timer | None = None

        def handle_exit(self, sig: int, frame: FrameType | None) -> None:
            if self.deadline is None:
                code = 130 if sig == signal.SIGINT else 0
                self.deadline = threading.Timer(SHUTDOWN_DEADLINE_S, _exit_now, args=(sig, code))
                self.deadline.daemon = True
                self.deadline.start()
            super().handle_exit(sig, frame)

    return Server(config)


def _exit_now(sig: int, code: int) -> None:
    log.warning(
        "%s: still stopping after %.1f s; exiting now (a write in progress, if any, is "
        "left out whole)",
        signal.Signals(sig).name,
        SHUTDOWN_DEADLINE_S,
    )
    logging.shutdown()
    os._exit(code)


class _Terminated(Exception):
    """SIGTERM arrived (uvicorn re-raises it once its own graceful shutdown is done)."""


def _terminated(signum: int, frame: object) -> None:
    # uvicorn handles SIGTERM while serving, then restores this handler and raises the
    # signal again; with the default handler the process would die there, before the bus,
    # the workers and the store are closed (and the owner lock released in order).
    raise _Terminated


def cluster_key(settings: Settings) -> ClusterKey | None:
    """The cluster key of ``settings`` (None if unset or empty; ``ValueError`` if short)."""
    from server.protocol.cluster_auth import ClusterKey

    if settings.cluster_key is None or not settings.cluster_key.get_secret_value():
        return None
    return ClusterKey(settings.cluster_key.get_secret_value())


def check_cluster_settings(settings: Settings) -> str | None:
    """Why a server with ``settings`` may not run, or None: a bad cluster key, or none on
    a store meant for several instances (PostgreSQL) without ``trusted_bus``."""
    try:
        key = cluster_key(settings)
    except ValueError as err:
        return f"BEACONLOC_CLUSTER_KEY: {err}"
    db_url = settings.db_url.get_secret_value() if settings.db_url is not None else ""
    if key is None and db_url and not settings.trusted_bus:
        return (
            "a server on a shared PostgreSQL store (BEACONLOC_DB_URL) runs as one instance of a "
            "cluster, and without a cluster key anyone on the bus can act as a member: set "
            "BEACONLOC_CLUSTER_KEY (the same secret on every instance; e.g. python -c 'import "
            "secrets; print(secrets.token_urlsafe(32))'), or BEACONLOC_TRUSTED_BUS=1 if no one "
            "else can reach the bus"
        )
    return None


def api_token(settings: Settings) -> str | None:
    """The API token that REST and the viewer both require, or None when the API is open.
    An empty token (compose passes ``${BEACONLOC_API_TOKEN:-}``) means none, not ""."""
    if settings.api_token is None:
        return None
    return settings.api_token.get_secret_value() or None


def _start_viewer(
    settings: Settings, service: LocalizationService, fleet: FleetHandle | None = None
) -> Viewer | None:
    """The 3D viewer on ``http_host:viewer_port`` (None if disabled or it cannot start),
    behind the API token (read-only until a browser signs in with it) and the
    ``viewer_origins`` allow-list."""
    if not settings.viewer:
        return None
    if settings.protect_reads and api_token(settings) is not None:
        # Viser broadcasts one scene to every connection: it cannot keep poses and maps
        # from a browser that has not signed in, so it would undo protect_reads.
        log.error(
            "the 3D viewer is not started: protect_reads is set and the viewer shows "
            "poses and maps to every browser that reaches its port (set "
            "BEACONLOC_VIEWER=false, or unset BEACONLOC_PROTECT_READS to serve it)"
        )
        return None
    from server.protocol.keys import Keys
    from web.viewer import Viewer, ViewerConfig

    token = api_token(settings)
    viewer = Viewer(
        service,
        ViewerConfig(
            host=settings.http_host,
            port=settings.viewer_port,
            origins=tuple(settings.viewer_origins),
        ),
        keys=Keys(settings.key_prefix),
        api_token=token,
        fleet=fleet,
    )
    try:
        viewer.start()
    except (OSError, RuntimeError) as err:
        log.error("the 3D viewer did not start: %s", err)
        return None
    return viewer
