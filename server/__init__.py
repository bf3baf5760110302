"""The cfdash HTTP service.

    server.app.create_app(settings)   the FastAPI app (the run manager at app.state.manager)
    server.manager.RunManager         the registry of runs: create, list, get, command, telemetry
    server.worker.Worker              a run's thread: owns the loop, paces it, applies commands
    server.run.Run                    one run's state and its fan-out (store, recording, subscribers)
    server.archive                    per-run files, summary file, reload of earlier runs
    server.commands                   Pause, Resume, Stop, InjectShift (typed commands)
    server.schemas                    pydantic bodies, converted once to the core's RunSpec / Shift
    server.limits                     every limit, defined once
    server.settings.Settings          host, ports, data dir, token
    server.cli                        the `cfdash serve` plugin

Nothing is imported here, so `cfdash --help` stays fast.
"""
