"""`humanego serve`: the whole service on one machine; `humanego watch`: the watcher alone;
`humanego server`: the local Prefect server that flow-running commands share."""

from __future__ import annotations

import logging

import typer

from flows.cli.app import app, command, configure_logging, one_line_errors


@command("serve")
def serve_command(
    host: str | None = typer.Option(None, "--host", help="bind address [HUMANEGO_HOST, 127.0.0.1]"),
    port: int | None = typer.Option(
        None, "--port", help="server and UI port [HUMANEGO_PORT, 4200]"
    ),
) -> None:
    """Start the Prefect server, serve every deployment and watch the inbox (Ctrl-C stops).

    A --host other than a loopback address needs credentials (HUMANEGO_SERVER_AUTH_FILE: a
    file holding user:password), never given on the command line.
    """
    from flows.service.settings import get_service_settings
    from flows.service.supervise import check_exposure, run_service

    settings = get_service_settings()
    update = {k: v for k, v in {"host": host, "port": port}.items() if v is not None}
    settings = settings.model_copy(update=update)
    check_exposure(settings)  # before any logging or child process
    configure_logging()
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per health poll otherwise
    run_service(settings)


@command("watch")
def watch_command() -> None:
    """Only the inbox watcher, against the Prefect server at PREFECT_API_URL (scale-out)."""
    from flows.service.settings import get_service_settings
    from flows.service.supervise import run_watcher

    configure_logging()
    logging.getLogger("httpx").setLevel(logging.WARNING)
    run_watcher(get_service_settings())


server_app = typer.Typer(help="The Prefect server flow-running commands use (status, stop).")


@server_app.command("status")
@one_line_errors
def server_status() -> None:
    """Print the data dir's running server: its API URL, owner process and kind."""
    from flows.service.local_server import read_server
    from flows.service.settings import get_service_settings

    info = read_server(get_service_settings())
    if info is None:
        typer.echo("no server: the next flow-running command starts a local one")
        return
    typer.echo(f"{info.url} ({info.kind}, pid {info.pid})")


@server_app.command("stop")
@one_line_errors
def server_stop() -> None:
    """Stop the local server now (it also stops itself when idle)."""
    from flows.service.local_server import stop_server
    from flows.service.settings import get_service_settings

    info = stop_server(get_service_settings())
    typer.echo("no local server was running" if info is None else f"stopped {info.url}")


app.add_typer(server_app, name="server")
