"""The cfdash HTTP service.

    server.app.create_app(settings)   the FastAPI app (the run manager at app.state.manager)
    server.manager.RunManager         runs, commands, telemetry, recordings (thread-safe)
    server.settings.Settings          host, ports, data dir, token, limits
    server.cli                        the `cfdash serve` plugin

Nothing is imported here, so `cfdash --help` stays fast.
"""
