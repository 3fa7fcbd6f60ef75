"""Server configuration: ``D3P_*`` environment variables, overridden by command-line flags."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

REPO_ROOT = Path(__file__).resolve().parents[2]
# The bundled policies: the Lift D3P policy (base policy + trained stride adaptor; the default,
# d3p mode unless a request asks for fixed steps), the behaviour-cloning policy it started from,
# and the Square D3P policy (seed 1 on the 91%-at-K=10 BC base square-bc-t, DPPO's 1024-wide network;
# 97/100 at 5.88 NFE, the better of the protocol's two Square seeds).
BUNDLED_POLICIES = [
    f"lift={REPO_ROOT / 'checkpoints' / 'lift-d3p'}",
    f"lift-bc={REPO_ROOT / 'checkpoints' / 'lift-bc'}",
    f"square={REPO_ROOT / 'checkpoints' / 'square-d3p-t-s1'}",
]


class ServerSettings(BaseSettings):
    """Every knob of the server; each is also a flag (``--max-batch-size`` for ``max_batch_size``)."""

    model_config = SettingsConfigDict(env_prefix="D3P_", env_nested_delimiter=None)

    # NoDecode: the env var is "name=dir,name=dir", split by the validator below, not JSON.
    policies: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: list(BUNDLED_POLICIES), description="NAME=CHECKPOINT_DIR, repeatable"
    )
    default_policy: str = Field("", description="policy answering requests that name none (default: the first)")
    host: str = Field("0.0.0.0", description="address both transports bind")
    grpc_port: int = Field(50051, ge=0, le=65535, description="gRPC port (0 = pick a free one)")
    http_port: int = Field(8000, ge=0, le=65535, description="HTTP port (0 = pick a free one)")
    openpi_port: int | None = Field(
        None, ge=0, le=65535, description="port of the openpi-compatible websocket endpoint (unset = off; 0 = pick a free one)"
    )
    max_batch_size: int = Field(64, ge=1, description="rows per engine step (1 = no batching)")
    max_inflight: int = Field(256, ge=1, description="admitted requests beyond which new ones are rejected")
    max_request_bytes: int = Field(1 << 20, ge=1024, description="largest accepted request body")
    default_timeout_s: float = Field(10.0, gt=0, description="deadline for HTTP requests that set none")
    device: str = Field("auto", description="'auto' (CUDA when available), 'cpu', 'cuda[:N]'")
    threads: int = Field(1, ge=1, description="torch intra-op threads of the engine")
    token: str | None = Field(None, description="bearer token required on both transports (unset = open)")
    tls_cert: Path | None = Field(None, description="PEM certificate: serve TLS on both transports")
    tls_key: Path | None = Field(None, description="PEM private key for tls_cert")
    obs_bound: float = Field(
        20.0,
        gt=0,
        allow_inf_nan=False,
        description="largest accepted |observation| after the policy's normalisation (its training data spans [-1, 1]); beyond it: INVALID_ARGUMENT / 422",
    )
    slo_p99_ms: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="latency objective: under load, cap d3p rows' NFE so predicted latency stays within it (unset = no cap)",
    )
    frontends: int = Field(
        1,
        ge=1,
        le=32,
        description="frontend processes sharing both ports (SO_REUSEPORT) over one engine process; more than 1 adds a supervisor process",
    )
    engine: Literal["process", "inprocess"] = Field(
        "process",
        description="'process': the engine in a process of its own (many clients); 'inprocess': on a thread of the server's process (one robot at the edge, batch 1)",
    )
    drain_timeout_s: float = Field(30.0, ge=0, description="on SIGTERM, how long in-flight requests may take")
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="debug | info | warning | error")

    @field_validator("policies", mode="before")
    @classmethod
    def _split(cls, v):
        if isinstance(v, str):
            return [p for p in v.split(",") if p]
        return v

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower(cls, v):
        return v.lower() if isinstance(v, str) else v

    @model_validator(mode="after")
    def _layout(self) -> ServerSettings:
        if self.engine == "inprocess" and self.frontends > 1:
            raise ValueError("engine 'inprocess' serves from one process: it cannot be shared by --frontends > 1")
        return self

    @model_validator(mode="after")
    def _tls_pair(self) -> ServerSettings:
        # Half a TLS configuration must never fall back to serving in the clear.
        if (self.tls_cert is None) != (self.tls_key is None):
            given, missing = ("tls_cert", "tls_key") if self.tls_key is None else ("tls_key", "tls_cert")
            raise ValueError(f"{given} is set but {missing} is not: TLS needs both (refusing to serve without TLS)")
        for name in ("tls_cert", "tls_key"):
            path = getattr(self, name)
            if path is not None and not path.is_file():
                raise ValueError(f"{name} {path} is not a readable file")
        return self

    def policy_map(self) -> dict[str, Path]:
        out: dict[str, Path] = {}
        for item in self.policies:
            name, sep, path = item.partition("=")
            if not sep or not name or not path:
                raise ValueError(f"policy must be NAME=CHECKPOINT_DIR, got {item!r}")
            if name in out:
                raise ValueError(f"policy name {name!r} given twice")
            out[name] = Path(path)
        if not out:
            raise ValueError("no policy to serve")
        return out


def describe_validation_error(e: ValidationError) -> str:
    """One line naming each bad setting with its flag and environment variable."""
    parts = []
    for err in e.errors():
        loc = [str(p) for p in err["loc"] if p != "__root__"]
        msg = err["msg"].removeprefix("Value error, ")
        if loc:
            name = loc[0]
            given = err.get("input")
            shown = f", got {str(given)[:100]!r}" if given is not None and not isinstance(given, dict) else ""
            parts.append(f"{name} (--{name.replace('_', '-')} / D3P_{name.upper()}): {msg}{shown}")
        else:
            parts.append(msg)
    return "; ".join(parts)
