"""Every limit of the service, defined once: the request schemas, the run manager, the routes and
the settings read them from here."""

from __future__ import annotations

# --- a run (POST /runs)
MAX_STEPS = 100_000_000          # `steps`, and a scenario_spec's `steps`
MIN_RATE_HZ = 0.001              # `rate_hz`: at slowest a step every 1000 s
MAX_RATE_HZ = 10_000.0           # `rate_hz`
MAX_SEED = 2**32 - 1             # `seed` (>= 0)
MAX_STEP_INDEX = 2**53           # a step number: a shift's `at`, the `since` of a page or a stream (a JSON
                                 # number is exact up to 2**53, whether read as an int or a float)
MAX_SCENARIO_SHIFTS = 500        # shifts in a `scenario_spec` (the core builds their schedule up front,
                                 # in time growing with the square of their number: 0.2 s here)
MAX_LIVE_SHIFTS = 1000           # shifts injected into one run (POST /runs/{id}/shifts, the panel)

# --- the size of a request
MAX_BODY_BYTES = 256 * 1024      # a request body (413 beyond): a scenario_spec of MAX_SCENARIO_SHIFTS
                                 # shifts written out in full is ~100 KB

# --- lengths of names and short strings in requests
MAX_SCENARIO_NAME = 200          # `scenario`, and a scenario_spec's `name`
MAX_DESCRIPTION = 2000           # a scenario_spec's `description`
MAX_CONTROLLER_NAME = 200
MAX_MODEL_NAME = 50
MAX_LOCKSTEP_NAME = 100          # the `lockstep_with` query parameter
MAX_SHIFT_WORD = 10              # a shift's `target` and `profile`
MAX_LAST_EVENT_ID = 30           # the SSE `Last-Event-ID` header

# --- the service
DEFAULT_MAX_RUNS = 8             # runs active (running or paused) at once; a lockstep pair counts as two
MAX_HISTORY = 1000               # finished runs kept in memory (the files stay on disk)
MAX_SUBSCRIBERS = 64             # per run: each costs the worker a callback per step
COMMAND_TIMEOUT_S = 10.0         # how long a command waits for the run's worker to take it
MIN_FREE_BYTES = 1 << 20       # a new run is refused (507) when the data dir has less free space
METRICS_DUTY = 0.1               # most of a run's time its metrics' recomputation may take (GET /runs/{id})
SUMMARY_EVERY_S = 2.0            # a running run's summary file is rewritten this often (and at each command)
GRACEFUL_SHUTDOWN_S = 1.0        # at a stop signal, requests still running get this long (streams end at once)
SHUTDOWN_JOIN_S = 3.0            # then the runs' workers get this long to stop and close their files
MAX_LAG_S = 1.0                  # a paced run further behind its schedule than this restarts the schedule

# --- telemetry pages and streams
MAX_PAGE = 10_000                # records per telemetry page, whatever `limit` asks
MAX_TELEMETRY_LIMIT = 100_000    # the largest `limit` accepted
SSE_QUEUE = 4096                 # events buffered per stream; the oldest are dropped for a slow client
