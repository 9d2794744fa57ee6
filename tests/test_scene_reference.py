"""docs/scene_reference.md is what tools/scene_reference.py writes from the models: each key, default, meaning."""
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tool():
    spec = importlib.util.spec_from_file_location("scene_reference", ROOT / "tools" / "scene_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_page_is_up_to_date():
    assert _tool().main(["--check"]) == 0, "run python tools/scene_reference.py"


def test_every_key_is_listed_with_its_default_and_a_meaning():
    from taichi_sph.app.scene import Scene
    from taichi_sph.config import AdvectConfig, RelaxConfig

    sections = dict(_tool().rows(Scene))
    rows = {r[0].strip("`"): r for table in sections.values() for r in table}
    for name, info in RelaxConfig.model_fields.items():
        assert f"relax.{name}" in rows, name
    assert set(k.split(".")[1] for k in rows if k.startswith("advect.") and k.count(".") == 1) == \
        set(AdvectConfig.model_fields)
    # the defaults as the models declare them
    assert rows["relax.threshold"][2] == "1.0" and rows["relax.method"][2] == "auto"
    assert rows["advect.max_steps"][2] == "5e7" and rows["relax"][2] == "absent"
    assert rows["fits[].y"][2] == "required" and rows["stokes.gradients"][2] == "['class', 'r0', 'r1']"
    # a field added without the comment that says what it means fails here
    assert all(r[3] for r in rows.values()), [k for k, r in rows.items() if not r[3]]
    # an indented comment line under a field continues its meaning
    assert rows["advect.average_window"][3].startswith("stokes_time_average over t in [a, b]")
    assert "lattice parity modes" in rows["diffusion.preconditioner"][3]
