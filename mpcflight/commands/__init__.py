"""One module per `mpcflight` verb; each has ``register(subparsers)`` that adds its parser and handler.

The CLI imports only the module of the verb it runs (``mpcflight.cli``), so each verb's imports sit at the top of
its module and ``mpcflight --help`` or ``check`` do not load the solvers; the one-line help of every verb is here.
"""

VERBS = {
    "fly": "fly a mission against the plant (two processes, lockstep by default)",
    "run": "run the companion against an autopilot that is already running",
    "check": "validate mission files (and their plant: block)",
    "plan": "feasibility (PFM, AF) and solve-time budget: LMPC or NMPC, and why",
    "compare": "fly missions with the LMPC and the NMPC and compare them",
    "analyze": "metrics, comparison tables and a flight report from run logs",
    "identify": "fit the vehicle model from flight logs (MCAP, ULog, DataFlash, tlog)",
    "bench": "solver timing, lockstep real-time factor, and do-mpc / CasADi peers",
    "sweep": "fly a grid of mission/controller parameters (Tables I-II), resumable",
}
