"""When a relaxation stops: the threshold, stagnation, a time limit, or max_iterations."""

import time
from typing import Optional

from taichi_sph.config import RelaxConfig

NORMS = ("mean", "rms", "max")


class StoppingRule:
    """Converged at norm <= threshold; stagnated after max(patience, it/4) iterations without a 1% gain.

    All three norms count for the gain (the max alone jumps about with the rearrangements), and the
    window grows with the run: late in a long descent 1% takes longer than early on, but it still comes.
    """

    def __init__(self, config: RelaxConfig, initial: dict, time_limit: Optional[float] = None,
                 t_start: Optional[float] = None, floor: float = 0.0):
        self.floor = floor   # a max at or below it is round-off: the precision resolves no smaller Stokes default
        self.norm, self.threshold = config.norm, float(config.threshold)
        self.patience, self.max_iterations = config.patience, config.max_iterations
        self.time_limit = time_limit
        self.t_start = time.perf_counter() if t_start is None else t_start
        self.best = {key: initial[key] for key in NORMS}
        self.best_at = 0

    def converged(self, stats: dict) -> bool:
        return stats[self.norm] <= self.threshold

    def where(self, stats: dict) -> str:
        return f"{self.norm} = {stats[self.norm]:.4g} > threshold {self.threshold:.4g}"

    def reason(self, it: int, stats: dict) -> str:
        """Why the run stops before converging (stagnation, time limit), or ''."""
        for key in NORMS:
            if stats[key] < 0.99 * self.best[key]:
                self.best[key] = stats[key]
                self.best_at = it
        if stats["max"] <= self.floor:   # threshold 0: round-off keeps making "1 % gains", stagnation never comes
            return (f"round-off: max = {stats['max']:.3g} is at the level the precision resolves ({self.floor:.3g}); "
                    f"{self.where(stats)}")
        if it - self.best_at >= max(self.patience, it // 4):
            return (f"stagnated: no 1% improvement of the mean, RMS or max Stokes default in "
                    f"{it - self.best_at} iterations; {self.where(stats)}")
        if self.time_limit is not None and time.perf_counter() - self.t_start > self.time_limit:
            return f"time limit ({self.time_limit:g} s) reached after {it} iterations: {self.where(stats)}"
        return ""

    def final_message(self, it: int, stats: dict, converged: bool, reason: str) -> str:
        if converged:
            return f"converged: {self.norm} = {stats[self.norm]:.4g} <= {self.threshold:.4g} after {it} iterations"
        return reason or f"max_iterations ({self.max_iterations}) reached: {self.where(stats)}"
