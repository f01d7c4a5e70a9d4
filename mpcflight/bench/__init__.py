"""Benchmarks that print numbers: solver timing, lockstep real-time factor, and peers on the same OCP.

```python
from mpcflight.bench.report import BenchOptions, run_bench

report = run_bench(BenchOptions(short=True))   # report.solvers, .realtime, .peers, .peer_ratios
```
"""
