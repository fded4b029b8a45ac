"""Joining a Ray cluster: the ``--address`` forms, a bounded connect and one-line errors.

Ray's own ``ray.init(address=...)`` waits minutes on a port where nothing listens, turns a
malformed address into a traceback and retries a refused token for 20 s; the driver checks the
address first, waits for the head's port at most ``--connect-timeout`` seconds, asks the head once
(which names a token mismatch at once) and only then calls ``ray.init`` (docs/distributed.md).
"""

from __future__ import annotations

import logging
import re
import socket
import threading
import time

from forestbench.core.errors import ConfigError

log = logging.getLogger(__name__)

#: HOST:PORT with a host name or IPv4 address (IPv6 addresses are not accepted).
_HOST_PORT = re.compile(r"(?P<host>[A-Za-z0-9](?:[A-Za-z0-9_.-]*[A-Za-z0-9])?):(?P<port>[0-9]{1,5})")
_CHECKS = (
    "check the address, that `ray start --head --port {port}` runs on {host} and that this node reaches it "
    "(the ports of docs/distributed.md open between the nodes)"
)
_TOKEN_HINT = (
    "the cluster uses token authentication: set RAY_AUTH_MODE=token (and the same token: "
    "~/.ray/auth_token, RAY_AUTH_TOKEN_PATH or RAY_AUTH_TOKEN) for the driver and on every node"
)


class ClusterError(ConfigError):
    """The Ray cluster named by --address cannot be joined (the message says why and what to check)."""


def check_address(address: str, what: str = "--address") -> tuple[str, int] | None:
    """``(host, port)`` of a HOST:PORT address, None for ``local`` and ``auto``; ClusterError otherwise.

    ``ray://`` (Ray Client) is refused: the driver writes the caches and tables, so it runs on a node
    of the cluster that sees the shared filesystem, and joins with HOST:PORT or ``auto``.
    """
    if address in ("local", "auto"):
        return None
    if address.startswith("ray://"):
        raise ClusterError(
            f"{what} {address}: Ray Client (ray://) is not supported; run forestbench on a node "
            f"of the cluster with --address HEAD_HOST:PORT (the head's GCS port, 6379 by default) "
            f"or auto"
        )
    m = _HOST_PORT.fullmatch(address)
    if m is None or not 1 <= int(m["port"]) <= 65535:
        raise ClusterError(
            f"{what} {address!r}: expected local, auto or HOST:PORT (a host name or IPv4 address "
            f"and the port of `ray start --head --port`, e.g. 10.0.0.1:6379)"
        )
    return m["host"], int(m["port"])


def resolve_auto() -> str:
    """The HOST:PORT ``--address auto`` joins: $RAY_ADDRESS, else what Ray finds on this node (the
    address file of the last ``ray start`` in Ray's default temp dir, else a running GCS)."""
    import os

    from ray._private.services import get_ray_address_from_environment

    env = os.environ.get("RAY_ADDRESS", "")
    if env:
        check_address(env, "$RAY_ADDRESS")
        return env
    try:
        return get_ray_address_from_environment("auto", None)
    except ConnectionError:
        raise ClusterError(
            "--address auto: no Ray cluster found: $RAY_ADDRESS is unset and no `ray start` on "
            "this node recorded one in Ray's default temp dir ($RAY_TMPDIR/ray, else /tmp/ray; "
            "`ray start --temp-dir` elsewhere is not found); pass --address HEAD_HOST:PORT"
        ) from None


def _checks(address: str) -> str:
    host, _, port = address.rpartition(":")
    return _CHECKS.format(host=host, port=port)


def wait_for_port(address: str, host: str, port: int, deadline: float, timeout_s: float) -> None:
    """Return once ``host:port`` accepts a TCP connection; ClusterError at ``deadline`` (time.monotonic)."""
    logged = False
    while True:
        try:
            socket.create_connection(
                (host, port), timeout=max(0.1, min(5.0, deadline - time.monotonic()))
            ).close()
            return
        except OSError as exc:
            reason = exc.strerror or type(exc).__name__
        if time.monotonic() >= deadline:
            raise ClusterError(
                f"no Ray head answers at {address} ({reason}) within {timeout_s:g} s "
                f"(--connect-timeout); {_checks(address)}"
            )
        if not logged:  # debug: the failure is one line
            log.debug("waiting for the Ray head at %s (%s; up to --connect-timeout)", address, reason)
            logged = True
        time.sleep(min(1.0, max(0.0, deadline - time.monotonic())))


def ask_head(address: str, deadline: float, timeout_s: float) -> None:
    """One request to the head's GCS (in a thread, bounded by ``deadline``): names a token mismatch."""
    from ray._raylet import GcsClient
    from ray.exceptions import AuthenticationError

    box: dict = {}

    def probe():
        try:
            GcsClient(address=address)
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            box["error"] = exc

    thread = threading.Thread(target=probe, name="forestbench-ray-probe", daemon=True)
    thread.start()
    thread.join(max(0.0, deadline - time.monotonic()))
    if thread.is_alive():
        raise ClusterError(
            f"{address} accepts connections but no Ray head answered within {timeout_s:g} s "
            f"(--connect-timeout); {_checks(address)}"
        )
    error = box.get("error")
    if isinstance(error, AuthenticationError) or "InvalidAuthToken" in str(error or ""):
        raise ClusterError(
            f"the Ray head at {address} refused this driver's token (InvalidAuthToken): {_TOKEN_HINT}"
        )
    if error is not None:
        raise ClusterError(
            f"cannot join the Ray cluster at {address} ({type(error).__name__}: "
            f"{str(error).splitlines()[0] if str(error) else ''}); {_checks(address)}"
        )


def wait_for_nodes(ray, address: str, nodes: int, deadline: float, timeout_s: float) -> int:
    """Wait until at least ``nodes`` Ray nodes are alive; their number, or ClusterError at ``deadline``."""
    while True:
        alive = sum(1 for n in ray.nodes() if n.get("Alive"))
        if alive >= nodes:
            return alive
        if time.monotonic() >= deadline:
            raise ClusterError(
                f"{alive} of the {nodes} nodes of --wait-nodes joined the Ray cluster at {address} "
                f"within {timeout_s:g} s (--connect-timeout); check `ray start --address {address}` "
                f"on the others "
                f"(its log, RAY_AUTH_MODE, the ports of docs/distributed.md)"
            )
        time.sleep(0.5)


def join(ray, address: str, timeout_s: float, wait_nodes: int = 0) -> None:
    """``ray.init`` on the cluster at ``address`` (HOST:PORT or auto) within ``timeout_s`` seconds of
    waiting, then wait for ``wait_nodes`` nodes; ClusterError (one line) when it cannot."""
    deadline = time.monotonic() + timeout_s
    target = resolve_auto() if address == "auto" else address
    host, port = check_address(target, "--address")
    wait_for_port(target, host, port, deadline, timeout_s)
    if address != "auto":  # auto may switch token mode on by itself (as ray.init does for a local cluster)
        ask_head(target, deadline, timeout_s)
    try:  # "auto" as given: then Ray itself switches token mode on where it finds a token
        ray.init(address="auto" if address == "auto" else target, configure_logging=False)
    except ConnectionError as exc:
        raise ClusterError(
            f"cannot join the Ray cluster at {target} ({str(exc).splitlines()[0]}); "
            f"{_checks(target)}; if its log shows InvalidAuthToken, {_TOKEN_HINT}"
        ) from None
    if wait_nodes:
        log.info(
            "%d Ray nodes alive at %s", wait_for_nodes(ray, target, wait_nodes, deadline, timeout_s), target
        )
