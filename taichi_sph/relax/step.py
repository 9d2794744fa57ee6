"""What one iteration of a relaxation method hands back to the loop."""

from dataclasses import dataclass


@dataclass
class Step:
    stats: dict          # {mean, rms, max} of |grad*_i 1| at the new point
    value: float         # the step taken (descent: alpha; fire: dt / h), the history's last column
    stalled: str = ""    # non-empty: the method can make no more progress (why); the point is unchanged
