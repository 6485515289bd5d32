"""Put this folder on PYTHONPATH to make a subprocess fail on any network attempt (IPv4/IPv6,
loopback included): the replay tests run the real CLI under it."""

import socket

_connect = socket.socket.connect


def _guarded(self, address):
    if self.family in (socket.AF_INET, socket.AF_INET6):
        raise OSError(f"netguard: network attempt to {address!r} (replay must stay offline)")
    return _connect(self, address)


socket.socket.connect = _guarded
socket.socket.connect_ex = _guarded
