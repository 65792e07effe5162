"""Service settings: one pydantic-settings class read from ``PROCAB_*`` environment variables."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Where procab keeps its data and how it runs. Every field can be set as ``PROCAB_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix="PROCAB_", env_file=".env", extra="ignore")

    data_dir: Path = Field(default=Path("var"), description="network artifacts and the embedded database")
    database_url: str | None = Field(
        default=None,
        description="SQLAlchemy URL; default: SQLite at DATA_DIR/procab.db (postgresql://… uses psycopg 3)",
    )
    require_auth: bool = Field(default=True, description="API calls need a key (Authorization: Bearer KEY)")
    embedded_worker: bool = Field(
        default=True, description="the API starts a background worker for jobs it queues (off when workers run)"
    )
    worker_nice: int = Field(
        default=10,
        ge=0,
        le=19,
        description="how much lower than the API's the CPU priority of `procab worker` and its fits is (POSIX "
        "niceness), so training on the API's machine leaves the requests their CPU; 0: the same",
    )
    weights_cache_mb: float = Field(
        default=512.0,
        gt=0,
        description="memory for the solver state of weights rows per API process (a row holds its factorisation "
        "and costs); the least recently used rows are dropped beyond it and rebuilt on their next request",
    )
    networks_cache_mb: float = Field(
        default=2048.0,
        gt=0,
        description="memory for loaded road networks per API process (graph, planners, matchers); a network "
        "idle for a minute makes room for another, and one that does not fit beside those in use is refused "
        "with 503 NetworkCapacity",
    )
    network_load_wait_s: float = Field(
        default=30.0,
        gt=0,
        description="how long a request waits for its network to load (once per process, in the background) "
        "before 503 NetworkLoading with Retry-After",
    )
    shutdown_timeout_s: int = Field(
        default=8,
        ge=1,
        description="on SIGTERM, how long `procab serve` lets in-flight requests finish before it exits",
    )
    live_trips_cache_mb: float = Field(
        default=1024.0,
        gt=0,
        description="memory for live trips' trackers per API process (four vectors over the network's segments "
        "a trip); the least recently updated trips are dropped beyond it and rebuilt from their stored points "
        "when they send again",
    )
    pretouch: bool = Field(
        default=True,
        description="touch the memory the weights cache may take when a network is loaded (resident from the "
        "start), so a new weights row does not fault pages in on the request path (app/memory.py)",
    )
    max_match_body_bytes: int = Field(
        default=16 * 1_048_576,
        ge=1024,
        description="largest body POST /v1/match accepts (a 200,000-point trace is ~7 MB of JSON)",
    )
    header_timeout_s: float = Field(
        default=10.0,
        gt=0,
        description="seconds a request's line and headers may take before the server answers 408 and closes "
        "the connection (procab serve)",
    )
    max_body_bytes: int = Field(
        default=1_048_576,
        ge=1024,
        description="largest request body accepted (413 beyond it); ~0.5 MB is a 10,000-point prediction",
    )
    cors_origins: list[str] = Field(
        default_factory=list,
        description="origins whose pages may call the API from a browser (CORS), a JSON list such as "
        '["https://app.example.com"] (["*"]: any); empty: none',
    )
    body_timeout_s: float = Field(
        default=30.0, gt=0, description="a request body must arrive within this many seconds (408 after)"
    )
    request_threads: int = Field(
        default=3,
        ge=1,
        le=256,
        description="threads per `procab serve` process running requests' blocking work (database, model); "
        "past a few they only contend for Python's interpreter lock (docs/api.md)",
    )
    max_connections: int = Field(
        default=512, ge=1, description="connections and tasks one `procab serve` process holds at once (503 after)"
    )
    raw_points_retention_days: float | None = Field(
        default=None,
        ge=0,
        description="drop raw GPS points of trips that ended this many days ago (`procab worker` does it hourly, "
        "`procab trips purge` at once); unset: keep them",
    )
    rate_limit_per_s: float = Field(
        default=50.0, gt=0, description="requests per second one API key may send, on average (429 beyond)"
    )
    rate_limit_burst: float = Field(default=100.0, ge=1, description="requests one API key may send at once")
    preload_networks: bool = Field(
        default=True,
        description="load and warm every registered network in the background when the API starts (/readyz "
        "says ready once they are); off: each loads at its first request",
    )
    demo_network: str = Field(default="demo", description="name of the embedded synthetic demo network")
    demo_segments: int = Field(default=4000, ge=100, description="size of the demo city in directed segments")
    demo_seed: int = Field(default=7, description="seed of the demo city")


def settings_table() -> str:
    """The README's settings table (Markdown): every field, its environment variable, default and meaning. A
    test compares it with the README, so the table is regenerated here, never edited by hand."""
    lines = ["| setting | environment variable | default | what it does |", "|---|---|---|---|"]
    for name, field in Settings.model_fields.items():
        default = field.get_default(call_default_factory=True)
        shown = "unset" if default is None else str(default).lower() if isinstance(default, bool) else str(default)
        lines.append(f"| {name} | `PROCAB_{name.upper()}` | {shown} | {field.description} |")
    return "\n".join(lines)


def get_settings(**overrides: object) -> Settings:
    """Build settings from the environment (never at import time), with explicit overrides on top."""
    return Settings(**overrides)  # type: ignore[arg-type]
