"""The address check of every connection a download opens: redirects and DNS answers included.

A manifest refuses a link-local URL (`curate.manifest.link_local`: 169.254.0.0/16, fe80::/10, the cloud
metadata services) and the download refuses a host name that resolves to one (`curate.download.fetch`); but a
server may answer with a redirect to such an address, and yt-dlp follows redirects wherever they lead. The
check therefore sits where every hop ends: the socket's ``connect``, seen through Python's audit hook
``socket.connect`` (PEP 578), which runs before the connection is made and aborts it by raising. It is armed
only while `guarded` runs (one download at a time per process), so nothing else this process does is checked.
"""

from __future__ import annotations

import ipaddress
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from kbr.curate.manifest import link_local


class RefusedAddress(PermissionError):
    """A download tried to connect to a link-local address (after a redirect, or a name resolving to one)."""


_state = threading.local()  # .refused: the addresses refused while `guarded` runs in this thread
_armed = 0  # `guarded` blocks running in this process
_installed = False
_lock = threading.Lock()


def _hook(event: str, args: tuple) -> None:
    if event != "socket.connect" or not _armed:
        return
    address = args[1]
    if not isinstance(address, tuple) or not address or not isinstance(address[0], str):
        return  # a Unix socket (the download limiter's manager), not a network address
    host = address[0].split("%")[0]
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return
    if link_local(host):
        refused = getattr(_state, "refused", None)
        if refused is not None:
            refused.append(host)
        raise RefusedAddress(f"connection to the link-local address {host} refused")


@contextmanager
def guarded() -> Iterator[list[str]]:
    """Refuse every connection to a link-local address while the block runs; yields the addresses refused."""
    global _armed, _installed
    with _lock:
        if not _installed:
            sys.addaudithook(_hook)  # (a hook cannot be removed: it does nothing while no block is armed)
            _installed = True
        _armed += 1
    _state.refused = refused = []
    try:
        yield refused
    finally:
        _state.refused = None
        with _lock:
            _armed -= 1
