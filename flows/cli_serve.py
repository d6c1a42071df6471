"""`humanego serve`: the whole service on one machine; `humanego watch`: the watcher alone."""

from __future__ import annotations

import logging

import typer

from flows.cli_app import command, configure_logging


@command("serve")
def serve_command(
    host: str | None = typer.Option(None, "--host", help="bind address [HUMANEGO_HOST, 127.0.0.1]"),
    port: int | None = typer.Option(
        None, "--port", help="server and UI port [HUMANEGO_PORT, 4200]"
    ),
) -> None:
    """Start the Prefect server, serve every deployment and watch the inbox (Ctrl-C stops)."""
    from flows.serve import run_service
    from flows.service_settings import get_service_settings

    configure_logging()
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per health poll otherwise
    settings = get_service_settings()
    update = {k: v for k, v in {"host": host, "port": port}.items() if v is not None}
    run_service(settings.model_copy(update=update))


@command("watch")
def watch_command() -> None:
    """Only the inbox watcher, against the Prefect server at PREFECT_API_URL (scale-out)."""
    from flows.serve import run_watcher
    from flows.service_settings import get_service_settings

    configure_logging()
    logging.getLogger("httpx").setLevel(logging.WARNING)
    run_watcher(get_service_settings())
