"""Error classes and the exit codes the command line maps them to (docs/conventions.md §5)."""


class SceneError(ValueError):
    """A scene or argument refused before any stage computes (exit 2); the message names the key."""


class CloudError(SceneError):
    """A cloud that cannot be used: bad file, nodes outside the domain, duplicates, no neighbours (exit 2)."""


class StabilityError(SceneError):
    """A fixed step beyond the stability bound of its method, refused before the run (exit 2)."""


class RunError(RuntimeError):
    """A failure while a stage computes: divergence, non-finite values, a solver that broke down (exit 1)."""


class StagingLost(RunError):
    """The run's staging folder was removed while it ran (its marker is gone): the run stops, nothing is committed
    (exit 1)."""


class OutputError(SceneError):
    """A path the package would replace or remove but does not own (not a run folder, the current folder, an
    input of the scene), or a target another run is writing: refused before anything is written (exit 2)."""


class BudgetError(SceneError):
    """A scene whose estimated memory or step count exceeds its budget, refused before allocating (exit 2)."""
