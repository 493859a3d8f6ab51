"""Test-suite network guard, installed at start-up in every Python process the tests start (`sitecustomize`).

Resolving or connecting to anything but the loopback interface raises, and is appended to the file named by
$SD2AIL_NETGUARD_LOG, so the test that caused it fails even where the caller swallows the error.
"""

from __future__ import annotations

import ipaddress
import os
import socket

LOCAL_NAMES = {"localhost", "localhost.localdomain", "ip6-localhost"}
_getaddrinfo = socket.getaddrinfo
_connect = socket.socket.connect
_connect_ex = socket.socket.connect_ex


def _is_local(host: object) -> bool:
    if host in (None, "") or (isinstance(host, str) and host.lower() in LOCAL_NAMES):
        return True
    try:
        return ipaddress.ip_address(host.decode() if isinstance(host, bytes) else str(host)).is_loopback
    except ValueError:
        return False


def _blocked(what: str) -> OSError:
    message = f"network guard: {what} blocked (the test suite must not reach the internet)"
    log = os.environ.get("SD2AIL_NETGUARD_LOG")
    if log:
        with open(log, "a") as f:
            f.write(f"pid {os.getpid()}: {what}\n")
    return OSError(message)


def _guarded_getaddrinfo(host, *args, **kwargs):
    if not _is_local(host):
        raise _blocked(f"resolving {host!r}")
    return _getaddrinfo(host, *args, **kwargs)


def _check(sock: socket.socket, address) -> None:
    if sock.family in (socket.AF_INET, socket.AF_INET6) and not _is_local(address[0]):
        raise _blocked(f"connecting to {address!r}")


def _guarded_connect(self, address):
    _check(self, address)
    return _connect(self, address)


def _guarded_connect_ex(self, address):
    _check(self, address)
    return _connect_ex(self, address)


def install() -> None:
    """Patch the socket module of this process (idempotent)."""
    socket.getaddrinfo = _guarded_getaddrinfo
    socket.socket.connect = _guarded_connect
    socket.socket.connect_ex = _guarded_connect_ex
