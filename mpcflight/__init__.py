"""The tools above both processes: the `mpcflight` CLI and its commands, `fly`/`run` orchestration, sweeps,
analysis and reports, benchmarks, identification and log reading. They import the plant, the companion and
flightcore; nothing imports them back."""
