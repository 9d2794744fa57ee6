"""scene_hash leaves null-valued keys out, so a key added later with a null default keeps the hashes of the runs
made before it; the committed runs of the gamma-h study (docs/data/gamma_sweep) seeded into a fresh staging
folder are reused by --resume (docs/bad_input.md, docs/studies.md)."""

import importlib.util
import json
from pathlib import Path

from taichi_sph.app.scene import Scene, expand_sweep, load_scene, parse_scene, scene_hash

ROOT = Path(__file__).resolve().parents[1]


def test_a_new_null_key_keeps_the_hash(monkeypatch):
    scene = parse_scene({"cloud": {"layout": "jittered", "n": 50}, "stokes": {}})
    ref = scene_hash(scene, "cpu", "f64")
    dump = Scene.model_dump

    def with_new_key(value):
        def patched(self, **kw):
            data = dump(self, **kw)
            data["stokes"]["a_key_added_later"] = value
            return data
        monkeypatch.setattr(Scene, "model_dump", patched)
        return scene_hash(scene, "cpu", "f64")

    assert with_new_key(None) == ref
    assert with_new_key(0.0) != ref   # a non-null default is a change of results, as any value


def test_committed_gamma_runs_are_reused(tmp_path):
    spec = importlib.util.spec_from_file_location("collect_gamma_sweep", ROOT / "tools" / "collect_gamma_sweep.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    committed = sorted(tool.DATA.glob("*/metrics.json"))
    assert len(committed) >= 2
    assert tool.seed(tmp_path / "out") == len(committed)
    subs = [sub for _, sub in expand_sweep(load_scene(ROOT / "scenes" / "gamma_sweep.yaml"))]
    for src in committed:
        done = tmp_path / "out.staging" / "runs" / src.parent.name / "metrics.json"
        m = json.loads(done.read_text())
        # what --resume checks (taichi_sph.app.sweep): a finished run under this run's scene hash
        assert m["status"] == "ok" and m["scene_hash"] == scene_hash(subs[int(src.parent.name)], m["arch"], m["precision"])
        assert m["advect"] == json.loads(src.read_text())["advect"]
