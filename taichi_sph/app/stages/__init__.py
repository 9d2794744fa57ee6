"""Scene stages: each module has ``run(ctx, cfg) -> dict`` (the stage's metrics section) and may have
``check(ctx, cfg)``, called before any stage computes, raising SceneError subclasses for bad input."""
