"""One module per `mpcflight` verb; each has ``register(subparsers)`` that adds its parser and handler."""

VERBS = ("fly", "run", "check", "plan", "compare", "analyze", "identify", "bench", "sweep")
