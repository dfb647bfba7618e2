"""Float32 verdicts near a margin, and their float64 recheck (issue 13).

A float32 run's verdict (status, first-event time) can differ from float64's where the
closed loop passes near a margin: a margin that ends at +0.01 scale in float64 may end at
-0.01 in float32, and where the error transform eta comes near 0 the law sig(eta)^{1/2}
has an unbounded slope, so the sampled-data loop chatters and amplifies rounding
(docs/results.md, "Float32 verdicts"). The criterion, on the float32 run's own metrics
(``Running.mins``, normalised by ``metrics.MARGIN_SCALES``: 5 px boundary, 10 px FOV,
0.1 m leader / obstacle / occlusion clearance):

- an ok run is *near a margin* when its smallest normalised margin is below ``delta``;
- a failure is near a margin when its cause is ambiguous: a second margin is also below
  ``delta`` at the event (boundary and FOV close together, say), or the cause has no
  margin to measure it by (behind, nonfinite, control_range);
- with ``failures = "all"`` every failure counts as near (its cause and time are then
  always the float64 ones).

``near_margin`` flags them (the ``near_margin`` column of a float32 sweep's results);
with ``recheck_float64 = true`` in the spec the runner re-runs the flagged scenarios in
float64 and reports their float64 verdicts (the float32 ones stay in ``status_f32``).
"""
from __future__ import annotations

import numpy as np

from ftibvs_jax import metrics
from ftibvs_jax.sim import STATUS_NAMES

DELTA = 0.2          # normalised margin (1 = one MARGIN_SCALES unit: 1 px boundary = 0.2)
# status name -> the margin (MARGIN_NAMES) that measures it; a status not here has none
_CAUSE_MARGIN = {"fov": "fov", "boundary": "boundary", "collision_leader": "leader",
                 "collision_obstacle": "obstacle", "occlusion": "occlusion"}


def near_margin(status, mins, delta: float = DELTA, failures: str = "ambiguous") -> np.ndarray:
    """bool [B]: the float32 verdicts to recheck.

    Args:
      status: int [B] status codes (``fj.STATUS_NAMES``); mins: [B, 5] ``Running.mins``
        (MARGIN_NAMES order, units px, px, m, m, m); delta: threshold on the normalised
        margins (margin / MARGIN_SCALES); failures: "ambiguous" (see the module
        docstring) or "all".
    """
    st = np.asarray(status).astype(np.int64)
    m = np.asarray(mins, np.float64) / np.asarray(metrics.MARGIN_SCALES)
    m = np.where(np.isnan(m), -np.inf, m)
    ok = st == 0
    near = np.zeros(st.shape, bool)
    near[ok] = m[ok].min(axis=1) < delta
    fail = ~ok
    if failures == "all":
        near[fail] = True
        return near
    if failures != "ambiguous":
        raise ValueError(f"failures must be 'ambiguous' or 'all', got {failures!r}")
    for i in np.flatnonzero(fail):
        code = int(st[i])
        cause = _CAUSE_MARGIN.get(STATUS_NAMES[code]) if 0 <= code < len(STATUS_NAMES) else None
        if cause is None:
            near[i] = True
        else:
            others = [metrics.column(m[i], k) for k in metrics.MARGIN_NAMES if k != cause]
            near[i] = bool(np.min(others) < delta)
    return near
