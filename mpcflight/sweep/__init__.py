"""Parameter sweeps of lockstep flights (the paper's Tables I-II): grid, trials, resume, local or Dask.

```python
from mpcflight.sweep import load_sweep, run_sweep

sweep = load_sweep(Path("sweeps/table1.yaml"), trials=3)            # or grid=["rate_hz=20,40"], sets=[...]
outcome = run_sweep(sweep, Path("logs/sweeps/table1"), cluster=None)  # None: local processes; "local": Dask
outcome.cells  # per-cell mean ± std, budget filter; outcome.files: runs.csv, table.csv/.parquet, heatmap.png
```
"""

from mpcflight.sweep.runner import SweepOutcome, report_sweep, run_sweep
from mpcflight.sweep.spec import RunSpec, Sweep, SweepError, load_sweep
from mpcflight.sweep.table import CellStats, aggregate, horizon_structure

__all__ = [
    "CellStats",
    "RunSpec",
    "Sweep",
    "SweepError",
    "SweepOutcome",
    "aggregate",
    "horizon_structure",
    "load_sweep",
    "report_sweep",
    "run_sweep",
]
