"""Put this folder on PYTHONPATH to make a subprocess fail on any network attempt — an IPv4/IPv6
connect (loopback included) or a name lookup — and, with NETGUARD_LOG set, append each attempt to
that file, so a test sees attempts that the code under test caught and swallowed."""

import os
import socket

_connect = socket.socket.connect
_LOG = os.environ.get("NETGUARD_LOG")


def _attempt(what: str) -> None:
    if _LOG:
        with open(_LOG, "a") as fh:
            fh.write(f"{os.getpid()} {what}\n")


def _guarded(self, address):
    if self.family in (socket.AF_INET, socket.AF_INET6):
        _attempt(f"connect {address!r}")
        raise OSError(f"netguard: network attempt to {address!r} (replay must stay offline)")
    return _connect(self, address)


def _lookup(host, *args, **kwargs):
    _attempt(f"getaddrinfo {host!r}")
    raise socket.gaierror(f"netguard: name lookup of {host!r} (offline)")


socket.socket.connect = _guarded
socket.socket.connect_ex = _guarded
socket.getaddrinfo = _lookup
socket.gethostbyname = _lookup
