"""`enfold info`: parameter counts of the paper presets on the meta device."""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from enfold.cli import main
from enfold.models.config import PRESETS
from enfold.models.summary import meta_model, parameter_counts


@pytest.mark.parametrize("name", ["paper-libero", "paper-robotwin", "paper-real"])
def test_paper_sizes(name):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    model = meta_model(PRESETS[name])
    assert all(t.is_meta for t in model.state_dict().values())
    counts = parameter_counts(PRESETS[name])
    grown_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mib < 500, f"building on meta grew the process by {grown_mib:.0f} MiB (3B weights are ~12 GiB)"
    assert counts["encoder U (DINOv3 ViT)"] == pytest.approx(840e6, rel=0.01)
    assert counts["generator G (Cosmos transformer)"] == pytest.approx(2.06e9, rel=0.01)
    assert counts["prediction head F"] == pytest.approx(142e6, rel=0.02)  # 10 x 1024-wide blocks + 5120/8192 I/O
    layers = PRESETS[name].action_head.num_layers
    assert counts["action head D"] == pytest.approx(layers * 12.6e6 + 2.3e6, rel=0.03)
    assert counts["video VAE (Wan, frozen)"] == pytest.approx(127e6, rel=0.01)


def test_info_command_prints_every_component(capsys):
    assert main(["info", "--preset", "paper-libero", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["preset"] == "paper-libero"
    assert row["parameters"]["generator G z projection (R2G)"] == 1280 * 1024 + 1024  # z at DINOv3's width


def test_console_script():
    script = shutil.which("enfold", path=str(Path(sys.executable).parent)) or shutil.which("enfold")
    assert script, "the `enfold` console script is not installed next to this interpreter"
    out = subprocess.run([script, "info", "--preset", "tiny"], capture_output=True, text=True, check=True).stdout
    assert "preset tiny" in out and "text encoder (frozen)" in out and "22,713,216" in out


def test_demo_and_study_take_a_head_stage_from_the_command_line(monkeypatch, tmp_path):
    import enfold.demo
    import enfold.study

    seen = {}
    monkeypatch.setattr(
        enfold.demo,
        "run_demo",
        lambda output, budget, seed, head_steps, reproducible, train_steps, task_demos: seen.update(
            demo=head_steps, reproducible=reproducible, train_steps=train_steps, task_demos=task_demos
        ),
    )
    monkeypatch.setattr(enfold.study, "run_study", lambda output, plan, parallel: seen.update(study=plan.budget))
    assert main(["demo", "--output", str(tmp_path / "d"), "--head-steps", "700"]) == 0
    assert main(["study", "--study", "recipe", "--output", str(tmp_path / "s"), "--head-steps", "900"]) == 0
    assert (seen["demo"], seen["reproducible"]) == (700, False)
    assert main(["demo", "--output", str(tmp_path / "d"), "--reproducible"]) == 0
    assert (seen["demo"], seen["reproducible"], seen["train_steps"]) == (None, True, None)
    assert main(["demo", "--output", str(tmp_path / "d"), "--budget", "long", "--train-steps", "12000"]) == 0
    assert seen["train_steps"] == 12000 and seen["task_demos"] == {}
    assert main(["demo", "--output", str(tmp_path / "d"), "--task-demos", "push-v3=80", "reach-v3=60"]) == 0
    assert seen["task_demos"] == {"push-v3": 80, "reach-v3": 60}
    assert main(["demo", "--output", str(tmp_path / "d"), "--task-demos", "push-v3:80"]) == 2  # named in the error
    assert (seen["study"].head_steps, seen["study"].name) == (900, "default+head900")
    assert main(["study", "--study", "recipe", "--output", str(tmp_path / "s"), "--train-steps", "600"]) == 0
    assert (seen["study"].train_steps, seen["study"].name) == (600, "default+steps600")
