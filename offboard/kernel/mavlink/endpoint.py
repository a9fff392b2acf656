"""Link URLs: ``udpin:HOST:PORT`` (bind, learn the peer from its packets), ``udpout:HOST:PORT`` (send first) and
serial devices ``DEVICE[:BAUD]``."""

from __future__ import annotations

from dataclasses import dataclass

from offboard.kernel.mavlink.codec import LinkError


@dataclass(frozen=True)
class Endpoint:
    """A parsed link URL: kind "udpin" | "udpout" | "serial", host (or device) and port (or baud)."""

    kind: str
    host: str
    port: int

    @classmethod
    def parse(cls, url: str, default_host: str = "0.0.0.0") -> "Endpoint":
        """``udpin:HOST:PORT``, ``udpout:HOST:PORT`` (also with ``://``; an empty HOST is default_host),
        or ``DEVICE[:BAUD]``."""
        text = url.strip()
        for kind in ("udpin", "udpout"):
            for prefix in (f"{kind}://", f"{kind}:"):
                if text.startswith(prefix):
                    host, sep, port = text[len(prefix):].rpartition(":")
                    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
                        raise LinkError(f"bad {kind} URL {url!r}: expected {kind}:HOST:PORT")
                    return cls(kind, host or default_host, int(port))
        if text.startswith("/dev/") or text.upper().startswith("COM"):
            device, sep, baud = text.rpartition(":")
            if sep and baud.isdigit():
                return cls("serial", device, int(baud))
            return cls("serial", text, 57600)
        raise LinkError(f"bad link URL {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT or DEVICE:BAUD")
