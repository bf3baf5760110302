"""Service settings: one frozen dataclass, from the command line and the environment.

Environment: CFDASH_TOKEN (the token every route but /health then needs), CFDASH_DATA_DIR,
CFDASH_MAX_RUNS, CFDASH_STATIC_DIR (where index.html lives; found automatically otherwise),
CFDASH_ALLOWED_HOSTS (comma-separated names a request's Host may give besides the loopback ones).
"""

from __future__ import annotations

import ipaddress
import os
import re
from dataclasses import dataclass, field

from .limits import DEFAULT_MAX_RUNS

LOOPBACK_NAMES = {"localhost", "localhost.localdomain", "ip6-localhost"}
# RFC 6265 cookie-octets: printable ASCII but space, DQUOTE, comma, semicolon and backslash
COOKIE_SAFE = re.compile(r"[\x21\x23-\x2b\x2d-\x3a\x3c-\x5b\x5d-\x7e]+")


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class Settings:
    host: str = "127.0.0.1"
    port: int = 8000
    panel_port: int | None = 8080
    data_dir: str = "data"
    demo: bool = True
    demo_rate_hz: float = 20.0
    demo_shift_period: int = 300
    max_runs: int = DEFAULT_MAX_RUNS
    token: str | None = None
    record: bool = True
    rerun_grpc_port: int | None = None
    rerun_web_port: int | None = None
    public_url: str | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port: must be 0..65535, got {self.port}")
        if self.panel_port is not None and not 0 <= self.panel_port <= 65535:
            raise ValueError(f"panel_port: must be 0..65535, got {self.panel_port}")
        if self.max_runs < 1:
            raise ValueError(f"max_runs: must be >= 1, got {self.max_runs}")
        if self.demo_rate_hz <= 0:
            raise ValueError(f"demo_rate_hz: must be > 0, got {self.demo_rate_hz}")
        if self.token is not None and not COOKIE_SAFE.fullmatch(self.token):
            raise ValueError("token: must be one or more printable ASCII characters without spaces or any of "
                             "\" , ; \\ (it goes in a header and a cookie as it is)")
        if self.rerun_web_port is not None and self.rerun_grpc_port is None:
            raise ValueError("rerun_web_port: needs rerun_grpc_port (the viewer shows the runs' live gRPC streams)")
        if not is_loopback(self.host) and not self.token:
            raise ValueError(f"host: refusing to bind {self.host!r} (not loopback) without a token; "
                             "set CFDASH_TOKEN so that mutating requests need 'Authorization: Bearer <token>'")

    @classmethod
    def from_env(cls, **over) -> Settings:
        env = os.environ
        kw: dict = {}
        if env.get("CFDASH_TOKEN"):
            kw["token"] = env["CFDASH_TOKEN"]
        if env.get("CFDASH_DATA_DIR"):
            kw["data_dir"] = env["CFDASH_DATA_DIR"]
        if env.get("CFDASH_MAX_RUNS"):
            try:
                kw["max_runs"] = int(env["CFDASH_MAX_RUNS"])
            except ValueError:
                raise ValueError(f"CFDASH_MAX_RUNS: must be an integer, got {env['CFDASH_MAX_RUNS']!r}") from None
        kw.update({k: v for k, v in over.items() if v is not None or k in ("panel_port",)})
        return cls(**kw)

    def allowed_host_names(self) -> frozenset[str] | None:
        """The names a request's Host header may give (DNS rebinding), None for any: bound to a
        wildcard address (0.0.0.0, ::) with no CFDASH_ALLOWED_HOSTS, where the token guards it."""
        extra = {h.strip().lower() for h in os.environ.get("CFDASH_ALLOWED_HOSTS", "").split(",") if h.strip()}
        if self.host in ("0.0.0.0", "::", "") and not extra:
            return None
        names = {"127.0.0.1", "localhost", "::1", self.host.strip("[]").lower(), *extra}
        if self.public_url:
            from urllib.parse import urlsplit

            public_host = urlsplit(self.public_url).hostname
            if public_host:
                names.add(public_host.lower())
        return frozenset(names)

    @property
    def base_url(self) -> str:
        if self.public_url:
            return self.public_url
        h = self.host if ":" not in self.host else f"[{self.host}]"
        if self.host in ("0.0.0.0", "::"):
            h = "127.0.0.1"
        return f"http://{h}:{self.port}"
