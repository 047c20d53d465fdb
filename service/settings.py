"""Service settings: every tunable that changes per deployment, read once.

Values come, highest priority first, from keyword arguments, ``GSSC_*`` environment variables,
an optional YAML/JSON settings file (``gssc serve --config FILE`` or ``GSSC_CONFIG_FILE``) and the
defaults below. The app reads them through :func:`get_settings` (one cached instance); tests pass a
``ServiceSettings`` to ``create_app`` instead of patching.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, PydanticBaseSettingsSource, SettingsConfigDict

from models.tta import TTA_MODES

ENV_PREFIX = "GSSC_"
CONFIG_FILE_ENV = "GSSC_CONFIG_FILE"
MIB = 1 << 20


class ServiceSettings(BaseSettings):
    """Settings of one service process (environment prefix ``GSSC_``, e.g. ``GSSC_PORT=8080``)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid", frozen=True)

    # --- models and compute
    model_repository: Path | None = Field(
        None,
        description="directory of models (<name>/config.json + safetensors) and deployment.json; "
        "None = the bundled models/zoo",
    )
    device: str = Field("cpu", description="torch device the models run on")
    dtype: Literal["float32", "bfloat16"] = Field("float32", description="compute dtype of the refiner")
    execution_path: str = Field(
        "auto",
        description="refiner execution path (models.backends.EXECUTION_PATHS); auto = the fastest "
        "path the refiner's stored fidelity gate allows (exact float32 paths need no gate)",
    )
    base_execution_path: str = Field(
        "auto",
        description="base execution path (models.bases.paths.BASE_PATHS); auto = the fastest path the "
        "base's gate record (gate.json beside its weights, for their sha256) measured and passed, else eager; "
        "execution_path=eager makes every stage eager",
    )
    torch_threads: int | None = Field(None, ge=1, description="torch intra-op threads; None = torch default")
    grid_shape: tuple[int, int, int] = Field(
        (256, 256, 32), description="voxel grid (X, Y, Z) every loaded model must share"
    )
    default_steps: int = Field(1, ge=1, le=100, description="refiner steps N when a request names none")
    max_steps: int = Field(100, ge=1, le=100, description="largest N a request may ask for")
    max_request_cost: float = Field(
        300.0,
        gt=0.0,
        description="compute budget of one request, seconds of the pipeline worker: the base plus TTA views x "
        "(the refiner's conditioning + steps x its step time), measured at warm-up; a request priced higher "
        "gets 422 before it is queued (the default, one request deadline, admits steps=4&tta=d4 and refuses "
        "steps=100&tta=d4 at the bundled pair's speed on a 2-vCPU EPYC, about 1.6 s a view-step)",
    )
    default_tta: Literal[TTA_MODES] = Field("none", description="test-time augmentation when a request names none")
    warmup_runs: int = Field(1, ge=0, description="dummy forwards per model before the service reports ready")
    compile_cache_dir: Path | None = Field(
        None,
        description="persistent torch.compile (inductor) cache of the compiling execution paths; None = "
        "TORCHINDUCTOR_CACHE_DIR if set, else $XDG_CACHE_HOME/gssc/inductor (~/.cache/gssc/inductor)",
    )
    warmup_delay_s: float = Field(0.0, ge=0.0, description="extra wait before ready (tests use it to observe warm-up)")

    # --- batching and limits
    max_batch_size: int = Field(1, ge=1, le=64, description="largest batch handed to the pipeline")
    max_wait_ms: float = Field(5.0, ge=0.0, description="how long the batcher waits to fill a batch")
    queue_size: int = Field(16, ge=1, description="requests that may wait in the queue; more get 429")
    request_deadline_s: float = Field(300.0, gt=0.0, description="a request not answered by then gets 504")
    latency_objective_s: float = Field(
        30.0,
        gt=0.0,
        description="p95 end-to-end latency objective, seconds, exported as gssc_latency_objective_seconds: the "
        "shipped alert GsscLatencyOverObjective (deploy/prometheus/rules) fires above it; the service itself "
        "never acts on it (30 s: a CPU request at the full grid with room to spare; a GPU deployment sets ~1 s)",
    )
    drain_timeout_s: float = Field(30.0, ge=0.0, description="how long shutdown waits for queued work")
    max_body_bytes: int = Field(24 * MIB, ge=1024, description="largest request body on the wire; more get 413")
    max_decompressed_bytes: int = Field(24 * MIB, ge=1024, description="largest body after zstd decoding; more get 413")
    max_scan_points: int = Field(400_000, ge=1, description="largest raw scan accepted (points)")
    body_read_timeout_s: float = Field(
        20.0, gt=0.0, description="longest stall while a request body arrives (no bytes for this long): 408"
    )

    # --- connections (service.connections; a proxy in front sets the same: deploy/nginx.conf, deploy/envoy.yaml)
    header_timeout_s: float = Field(
        10.0,
        gt=0.0,
        description="longest time from a request's first byte until its request line and headers are "
        "complete: 408 and the connection closes",
    )
    keep_alive_timeout_s: float = Field(
        5.0,
        gt=0.0,
        description="longest idle time of a connection with no request under way (a new connection "
        "before its first byte, or kept alive between requests): then it is closed",
    )
    max_connections: int = Field(
        1000, ge=1, description="open HTTP connections; one more is answered 503 (Retry-After) and closed at once"
    )
    max_header_bytes: int = Field(
        32 * 1024,
        ge=1024,
        description="largest request line plus headers, bytes on the wire: 431 and the connection closes",
    )
    max_header_count: int = Field(100, ge=8, description="most header fields a request may carry: 431")

    # --- network
    host: str = Field("127.0.0.1", description="bind address (loopback unless deliberately exposed)")
    port: int = Field(8000, ge=0, le=65535, description="TCP port")
    grpc_port: int | None = Field(
        None,
        ge=0,
        le=65535,
        description="TCP port of the KServe v2 / Triton gRPC protocol (service.grpc_server) on the same host, a "
        "setting of its own (not derived from port); the app serves it in its lifespan under `gssc serve` and "
        "`uvicorn --factory` alike; None (unset) = 8001 under `gssc serve`, none under the bare app factory; "
        "0 = no gRPC",
    )
    api_token: SecretStr | None = Field(
        None, description="bearer token required on every route but health and /metrics (API, docs, viewer)"
    )
    allowed_hosts: Annotated[tuple[str, ...] | None, NoDecode] = Field(
        None,
        description="Host header names accepted (comma-separated; '*.example.com' a suffix, '*' any); "
        "None = the loopback names on a loopback bind, plus the bind address (any IP address on 0.0.0.0/::) "
        "elsewhere",
    )
    cors_origins: Annotated[tuple[str, ...], NoDecode] = Field(
        (),
        description="origins allowed cross-origin requests (comma-separated 'scheme://host[:port]', '*' any); "
        "empty = CORS off",
    )
    api_docs: bool = Field(True, description="serve /docs (Swagger UI) and /redoc from locally installed assets")
    log_level: str = Field("info", description="uvicorn and service log level")

    @field_validator("model_repository", mode="before")
    @classmethod
    def _empty_repository_is_default(cls, value: Any) -> Any:
        return None if value in ("", None) else value

    @field_validator("api_token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, value: Any) -> Any:
        return None if value in ("", None) else value

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _split_hosts(cls, value: Any) -> Any:
        names = _split_list(value)
        return None if names is None or not names else tuple(n.lower() for n in names)

    @field_validator("allowed_hosts")
    @classmethod
    def _check_hosts(cls, value: tuple[str, ...] | None) -> tuple[str, ...] | None:
        for name in value or ():
            if "/" in name or "@" in name or " " in name:
                raise ValueError(f"allowed_hosts: {name!r} is not a host name (no scheme, path or user)")
        return value

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: Any) -> Any:
        origins = _split_list(value)
        return () if origins is None else tuple(o.rstrip("/") for o in origins)

    @field_validator("cors_origins")
    @classmethod
    def _check_origins(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for origin in value:
            scheme, sep, rest = origin.partition("://")
            if origin != "*" and (not sep or scheme not in ("http", "https") or not rest or "/" in rest):
                raise ValueError(f"cors_origins: {origin!r} is not an origin such as https://app.example.com or *")
        return value

    @model_validator(mode="after")
    def _check_consistency(self) -> "ServiceSettings":
        if self.default_steps > self.max_steps:
            raise ValueError(f"default_steps={self.default_steps} exceeds max_steps={self.max_steps}")
        if any(v < 1 for v in self.grid_shape):
            raise ValueError(f"grid_shape must be positive, got {self.grid_shape}")
        if (self.grid_shape[0] * self.grid_shape[1] * self.grid_shape[2]) % 8:
            raise ValueError(f"grid_shape {self.grid_shape} holds a voxel count not divisible by 8 (bit-packing)")
        return self

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings, _FileSettingsSource(settings_cls))

    @property
    def num_voxels(self) -> int:
        x, y, z = self.grid_shape
        return x * y * z

    @property
    def packed_bytes(self) -> int:
        return self.num_voxels // 8


def _split_list(value: Any) -> list[str] | None:
    """A comma-separated string (the environment) or a list (a settings file) as stripped, non-empty
    items; None stays None."""
    if value is None:
        return None
    items = value.split(",") if isinstance(value, str) else list(value)
    return [str(item).strip() for item in items if str(item).strip()]


def read_settings_file(path: str | os.PathLike) -> dict[str, Any]:
    """A YAML or JSON mapping of setting names (without the ``GSSC_`` prefix) to values."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"settings file {path} does not exist")
    text = path.read_text()
    data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(
            f"settings file {path} must hold a mapping of setting names to values, got {type(data).__name__}"
        )
    known = set(ServiceSettings.model_fields)
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"settings file {path}: unknown settings {unknown}; known: {sorted(known)}")
    return data


class _FileSettingsSource(PydanticBaseSettingsSource):
    """Settings from the file named by ``GSSC_CONFIG_FILE`` (lowest priority above the defaults)."""

    def get_field_value(self, field, field_name):  # pragma: no cover - __call__ does the work
        return None, field_name, False

    def __call__(self) -> dict[str, Any]:
        path = os.environ.get(CONFIG_FILE_ENV)
        return read_settings_file(path) if path else {}


@functools.lru_cache(maxsize=1)
def get_settings() -> ServiceSettings:
    """The process-wide settings, read once (environment and ``GSSC_CONFIG_FILE``)."""
    return ServiceSettings()
