"""``beaconloc demo``'s free-port check: the TIME_WAIT sockets a just-stopped demo leaves
behind do not make a port "in use" (a restart right after Ctrl-C works); a listener does."""

from __future__ import annotations

import socket

from beaconloc.demo import port_free


def _plain_bind_fails(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def test_time_wait_sockets_leave_the_port_free_and_a_listener_does_not() -> None:
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    port = listener.getsockname()[1]
    assert not port_free(port)  # a real listener: in use
    for _ in range(3):  # connections the server side closes first: TIME_WAIT on its port
        client = socket.create_connection(("127.0.0.1", port), timeout=10)
        accepted, _ = listener.accept()
        accepted.close()
        client.recv(1)  # the server's FIN has arrived
        client.close()
    listener.close()
    assert _plain_bind_fails(port), "no TIME_WAIT socket was left (the check tests nothing)"
    assert port_free(port)  # what the demo's restart asks: nothing listens any more
    again = socket.socket()
    again.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    again.bind(("127.0.0.1", port))  # and a server can indeed listen there now
    again.listen()
    try:
        assert not port_free(port)
    finally:
        again.close()
