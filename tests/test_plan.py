"""Assembly plans, their pictures and ``assemblerl assemble``, on proc_stool_s1 (a seat
and three identical legs) with hand-made perfect policies."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

from assemblerl.assembly.actions import decode, encode, make_action
from assemblerl.cli import app as cli_app
from assemblerl.cli_assemble import assemble_command
from assemblerl.env.assembly_env import AssemblyEnv
from assemblerl.oracle import correct_sequences
from assemblerl.plan import AssemblyPlan, PlanFormatError, load_plan, make_plan, write_plan
from assemblerl.plots import (
    StepStyle,
    plot_assembly_steps,
    plot_contact_sheet,
    plot_measures,
    plot_training,
)

FURNITURE = "proc_stool_s1"
FAST = StepStyle(dpi=40, size=(6.0, 4.2), max_faces=600)


@pytest.fixture(scope="module")
def env() -> AssemblyEnv:
    return AssemblyEnv(furniture=FURNITURE, n_points=2000, encoder="descriptor")


@pytest.fixture(scope="module")
def oracle(env) -> tuple[AssemblyPlan, list[int]]:
    """The plan of the ground-truth oracle: a correct sequence found from the start."""
    env.reset(seed=0)
    sequence = next(correct_sequences(env.ground_truth, env.state, np.random.default_rng(0)))
    actions = iter(sequence)
    return make_plan(lambda e, obs: next(actions), env), sequence


def real_site_policy(env: AssemblyEnv, obs: dict) -> int:
    """Join two real sites with matching labels (for procedural furniture such sites
    coincide exactly in the target, so this builds the target itself)."""
    f = env.furniture
    for index in np.flatnonzero(env.action_masks()):
        a = decode(int(index), f.n_parts, f.sites_per_part)
        if f.parts[a.i].sites[a.k].label_matches(f.parts[a.j].sites[a.l]):
            return int(index)
    raise AssertionError("no label-matching action left")


def _is_png(path) -> bool:
    return path.stat().st_size > 2000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_oracle_plan_is_a_correct_assembly(env, oracle):
    plan, sequence = oracle
    f = env.furniture
    assert plan.furniture == FURNITURE and plan.part_names == tuple(f.part_names)
    assert plan.sr_a and plan.sr_con == 1.0 and plan.ended_by == "complete"
    assert [s.action for s in plan.steps] == sequence
    assert len(plan.attached_steps) == len(plan.steps) == f.n_parts - 1
    assert sorted(s.part for s in plan.steps) == [i for i in range(f.n_parts) if i != f.seed]
    assert all(s.onto_name == f.parts[s.onto].name for s in plan.steps)
    assert [s.sr_con for s in plan.steps] == pytest.approx([1 / 3, 2 / 3, 1.0])
    assert plan.total_reward == pytest.approx(sum(s.reward for s in plan.steps))
    truth, final = env.ground_truth, env.state
    relative = final.relative_poses(f)
    for s in plan.steps:
        assert s.correct is True and s.outcome == "attached"
        assert s.reward == pytest.approx(sum(s.reward_terms.values()))
        a = decode(s.action, f.n_parts, f.sites_per_part)
        assert {(s.part, s.site), (s.onto, s.onto_site)} == {(a.i, a.k), (a.j, a.l)}
        assert s.site_name == f.parts[s.part].sites[s.site].name
        assert s.site_real == (not f.parts[s.part].sites[s.site].is_fake)
        np.testing.assert_allclose(s.relative_pose, relative[s.part], atol=1e-12)
        np.testing.assert_allclose(s.world_pose, final.poses[s.part], atol=1e-12)
        # where the ground truth expects the part: within its placement tolerance
        error, slot = truth.placement_error(s.part, s.relative_pose)
        assert error <= truth.tolerance(s.part) and slot == s.slot
        assert s.placement_error == pytest.approx(error)


def test_real_sites_rebuild_the_target_exactly(env):
    plan = make_plan(real_site_policy, env)
    f = env.furniture
    assert plan.sr_a and plan.label_sr_a and plan.ended_by == "complete"
    assert all(s.site_real and s.onto_site_real and s.label_correct for s in plan.steps)
    targets = f.target_poses()
    expected = {q: np.linalg.inv(targets[f.seed]) @ targets[q] for q in range(1, f.n_parts)}
    filled = []
    for s in plan.steps:  # each leg lands exactly on one leg's place in the target
        hits = [q for q, t in expected.items() if np.allclose(s.relative_pose, t, atol=1e-9)]
        assert len(hits) == 1, s.relative_pose
        filled += hits
    assert sorted(filled) == [1, 2, 3]
    np.testing.assert_allclose(plan.display_pose, targets[f.seed], atol=1e-12)
    # incompleteness drops with every part; the seed alone is the worst
    curve = [plan.initial_incompleteness] + [s.incompleteness for s in plan.steps]
    assert np.all(np.diff(curve) < 0)


def test_invalid_actions_are_recorded(env, tmp_path):
    """Attach leg1, join seat and leg1 again (both assembled), then leg2 to leg3
    (neither assembled: Alg. 1 ends the episode)."""
    f = env.furniture
    n, s = f.n_parts, f.sites_per_part
    script = iter(
        [
            encode(make_action(0, 0, 1, 0), n, s),
            encode(make_action(0, 1, 1, 1), n, s),
            encode(make_action(2, 0, 3, 0), n, s),
        ]
    )
    plan = make_plan(lambda e, obs: next(script), env)
    assert [st.outcome for st in plan.steps] == ["attached", "both_assembled", "neither_assembled"]
    assert plan.ended_by == "reward" and not plan.sr_a and plan.sr_con == pytest.approx(1 / 3)
    both, neither = plan.steps[1:]
    assert (both.onto, both.onto_site, both.part, both.site) == (0, 1, 1, 1)
    assert (neither.onto_name, neither.part_name) == ("leg2", "leg3")
    for st in (both, neither):
        assert st.relative_pose is None and st.world_pose is None and st.correct is None
        assert st.incompleteness == plan.steps[0].incompleteness  # nothing changed
        assert st.reward == pytest.approx(sum(st.reward_terms.values()))
    assert set(plan.relative_poses()) == {0, 1}
    assert load_plan(write_plan(plan, tmp_path / "p.json")).to_json() == plan.to_json()
    paths = plot_assembly_steps(f, plan, tmp_path, style=FAST)
    assert len(paths) == 4 and all(_is_png(p) for p in paths)


@pytest.mark.parametrize(("max_steps", "ended_by"), [(1, "reward"), (2, "step limit")])
def test_a_reward_ending_on_the_last_allowed_step_is_named(max_steps, ended_by):
    # Alg. 1 ends the episode at "neither assembled" even when that step is the last one
    # allowed (the episode is then also truncated); a step limit alone is the limit
    env = AssemblyEnv(furniture=FURNITURE, n_points=2000, encoder="descriptor", max_steps=max_steps)
    n, s = env.furniture.n_parts, env.furniture.sites_per_part
    neither, attach = encode(make_action(2, 0, 3, 0), n, s), encode(make_action(0, 0, 1, 0), n, s)
    script = iter([neither] if max_steps == 1 else [attach, attach])  # then both assembled
    plan = make_plan(lambda e, obs: next(script), env)
    assert plan.ended_by == ended_by and len(plan.steps) == max_steps


def test_a_plan_names_the_n_th_its_reward_used():
    # reward_kwargs' n_th is what the rewards beside it were decided by, not the preset's
    env = AssemblyEnv(
        furniture=FURNITURE, n_points=2000, encoder="descriptor", reward_kwargs={"n_th": 3}
    )
    env.reset(seed=0)
    sequence = iter(next(correct_sequences(env.ground_truth, env.state, np.random.default_rng(0))))
    plan = make_plan(lambda e, obs: next(sequence), env)
    assert plan.n_th == 3 != env.preset.n_th
    assert all(s.reward == (5.0 if s.incorrectness <= 3 else -5.0) for s in plan.steps)


def test_json_round_trip(oracle, tmp_path):
    plan, _ = oracle
    path = write_plan(plan, tmp_path / "sub" / "plan.json")
    assert [p.name for p in path.parent.iterdir()] == ["plan.json"]  # no temporary left
    loaded = load_plan(path)
    assert loaded.to_json() == plan.to_json()
    assert loaded.sr_a is True and loaded.steps[0].site_name == plan.steps[0].site_name
    for a, b in zip(loaded.steps, plan.steps, strict=True):
        assert isinstance(a.relative_pose, np.ndarray) and a.relative_pose.shape == (4, 4)
        np.testing.assert_array_equal(a.relative_pose, b.relative_pose)
        np.testing.assert_array_equal(a.world_pose, b.world_pose)
        assert a.reward_terms == b.reward_terms and a.correct == b.correct
    data = json.loads(path.read_text())
    assert data["steps"][0]["relative_pose"][3] == [0.0, 0.0, 0.0, 1.0]


def test_load_plan_errors(oracle, tmp_path):
    plan, _ = oracle
    with pytest.raises(PlanFormatError, match="cannot read"):
        load_plan(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(PlanFormatError, match="cannot read"):
        load_plan(bad)
    data = plan.to_dict()
    del data["sr_a"]
    bad.write_text(json.dumps(data))
    with pytest.raises(PlanFormatError, match=r"missing fields \['sr_a'\]"):
        load_plan(bad)
    data = plan.to_dict()
    data["steps"][0]["relative_pose"] = [[1.0, 0.0]]
    bad.write_text(json.dumps(data))
    with pytest.raises(PlanFormatError, match="4x4"):
        load_plan(bad)


def test_plots_write_pngs(env, oracle, tmp_path):
    plan, _ = oracle
    paths = plot_assembly_steps(env.furniture, plan, tmp_path / "steps", style=FAST)
    assert [p.name for p in paths] == ["step_00.png", "step_01.png", "step_02.png", "step_03.png"]
    assert all(_is_png(p) for p in paths)
    assert sorted(p.name for p in (tmp_path / "steps").iterdir()) == [p.name for p in paths]
    assert _is_png(plot_contact_sheet(env.furniture, plan, tmp_path / "sheet.png", style=FAST))
    assert _is_png(plot_measures(plan, tmp_path / "measures.png", dpi=40))
    rows = [
        {
            "timesteps": t,
            "wall_time": 2.0 * t,
            "episode_reward": t / 10,
            "sr_con": t / 400,
            "sr_a": float(t == 400),
            "label_sr_con": t / 400,
        }
        for t in (100, 200, 300, 400)
    ]
    assert _is_png(plot_training(rows, tmp_path / "training.png", dpi=40))
    assert _is_png(plot_training([], tmp_path / "empty.png", dpi=40))


def test_plots_reject_another_furniture(oracle, tmp_path):
    from assemblerl.furniture.procedural import from_name

    plan, _ = oracle
    with pytest.raises(ValueError, match="does not match"):
        plot_assembly_steps(from_name("proc_table_s0"), plan, tmp_path)


# --------------------------------------------------------------------------- CLI


def _app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def main() -> None:
        """Test app."""

    app.command("assemble")(assemble_command)
    return app


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run directory with an untrained policy as best_model.zip (no training)."""
    from assemblerl.training import CONFIG_FILE, TrainConfig, make_env_fn, make_model, save_model

    run = tmp_path_factory.mktemp("run")
    config = TrainConfig(
        furniture=FURNITURE,
        encoder="descriptor",
        n_points=2000,
        env_kwargs={"obs_layout": "matrix"},
    )
    config.save(run / CONFIG_FILE)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the policy's orthogonal init is slow on busy threads
    try:
        model = make_model(config, make_env_fn(config)(), run)
    finally:
        torch.set_num_threads(threads)
    save_model(model, run / "best_model.zip")
    return run


def test_cli_assemble(run_dir, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(_app(), ["assemble", str(run_dir), "--out", str(out)])
    assert result.exit_code == 0, result.output
    plan = load_plan(out / "plan.json")
    assert plan.furniture == FURNITURE and len(plan.steps) >= 1
    assert "ground truth" in result.output and "SR_con" in result.output
    steps = sorted((out / "steps").iterdir())
    assert len(steps) == len(plan.steps) + 1 and all(_is_png(p) for p in steps)
    for name in ("measures.png", "training.png", "steps.png"):
        assert _is_png(out / name)


def test_cli_errors_exit_2(run_dir, tmp_path):
    runner, app = CliRunner(), _app()
    result = runner.invoke(app, ["assemble", str(tmp_path / "nope")])
    assert result.exit_code == 2
    assert "no such run directory" in result.output
    result = runner.invoke(app, ["assemble", str(run_dir), "--model", "final_model.zip"])
    assert result.exit_code == 2 and "no such model file" in result.output
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text("{ corrupt")
    result = runner.invoke(app, ["assemble", str(broken)])
    assert result.exit_code == 2 and "cannot read the run's config" in result.output
    (broken / "config.json").write_text((run_dir / "config.json").read_text())
    (broken / "best_model.zip").write_bytes(b"not a zip")
    result = runner.invoke(app, ["assemble", str(broken), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "not a loadable model" in result.output
    assert not (tmp_path / "o").exists()


def test_cli_assemble_checks_out_before_playing(run_dir, tmp_path, monkeypatch):
    import assemblerl.plan

    def no_episode(*args, **kwargs):
        raise AssertionError("the episode was played before --out was checked")

    monkeypatch.setattr(assemblerl.plan, "make_plan", no_episode)
    runner, app = CliRunner(), _app()
    config = run_dir / "config.json"
    before = config.read_text()
    for out, message in (
        (config, "config.json: exists and is not a folder (--out)"),
        (config / "sub", "config.json: not a folder, cannot hold"),
    ):
        result = runner.invoke(app, ["assemble", str(run_dir), "-o", str(out)])
        assert result.exit_code == 2, result.output
        assert "Traceback" not in result.output
        text = " ".join(result.output.split())
        assert text.startswith("error:") and str(config) in text and message in text
    assert config.read_text() == before
    taken = tmp_path / "taken"
    (taken / "plan.json").mkdir(parents=True)
    result = runner.invoke(app, ["assemble", str(run_dir), "-o", str(taken)])
    assert result.exit_code == 2 and "plan.json: exists and is not a file" in result.output


def test_cli_assemble_write_error_exits_2_and_leaves_nothing(run_dir, tmp_path, monkeypatch):
    import assemblerl.plots

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(assemblerl.plots, "plot_assembly_steps", disk_full)  # after plan.json
    out = tmp_path / "new" / "assembly"
    result = CliRunner().invoke(_app(), ["assemble", str(run_dir), "-o", str(out)])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    text = " ".join(result.output.split())
    assert text.startswith("error:") and str(out) in text and "No space left" in text
    assert list(tmp_path.iterdir()) == []  # no staged files, no half-made folders


def test_publish_replaces_the_outputs_of_an_earlier_plan(tmp_path):
    from assemblerl.cli_assemble import publish

    def write(n_steps):
        def fill(folder):
            (folder / "plan.json").write_text(f"{n_steps} steps")
            (folder / "steps").mkdir()
            for k in range(n_steps + 1):
                (folder / "steps" / f"step_{k:02d}.png").write_text(str(n_steps))

        return fill

    out = tmp_path / "out"
    publish(out, write(3))
    (out / "notes.txt").write_text("mine")
    (out / "training.png").write_text("an assemble's curves")  # not written by the next
    publish(out, write(1))
    assert (out / "plan.json").read_text() == "1 steps"
    assert sorted(p.name for p in (out / "steps").iterdir()) == ["step_00.png", "step_01.png"]
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "plan.json", "steps"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.update(seed=99), r"plan: seed 99 is not a part index \(0\.\.3\)"),
        (lambda d: d.update(seed="top"), "plan: seed must be int, got 'top'"),
        (lambda d: d.update(sr_con="high"), "plan: sr_con must be float, got 'high'"),
        (lambda d: d.update(steps="abc"), "plan: steps must be a list"),
        (lambda d: d.update(steps=[{"a": 1}]), r"missing fields"),
        (lambda d: d.update(steps=["ab"]), "a step is a JSON object"),
        (lambda d: d["steps"][0].update(part=42), r"step 1: part 42 is not a part index"),
        (lambda d: d["steps"][0].update(reward_terms=[1, 2]), "step 1: reward_terms must be"),
        (lambda d: d["steps"][0].update(relative_pose=None), "attached step needs relative_pose"),
    ],
)
def test_load_plan_checks_types_and_indices(oracle, tmp_path, change, message):
    """Malformed plans used to load and then fail in the plots with untyped errors."""
    plan, _ = oracle
    data = plan.to_dict()
    change(data)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    with pytest.raises(PlanFormatError, match=message) as info:
        load_plan(bad)
    assert str(bad) in str(info.value)


def test_pictures_decimate_big_meshes_without_holes():
    """A mesh over the face budget is decimated, not thinned to a random subset of its
    faces (which left holes all over a detailed part): the sphere keeps its area."""
    import trimesh

    from assemblerl import render

    class Part:  # what the renderer reads of a part
        mesh = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces

    vertices, faces = render._simplified(Part, 2000)
    assert 1500 <= len(faces) <= 2000
    area = trimesh.Trimesh(vertices, faces, process=False).area
    assert area == pytest.approx(Part.mesh.area, rel=0.02)  # a 2000-face subset: ~10 %
    assert render._simplified(Part, 2000)[1] is faces  # decimated once per mesh and budget
    small, budget = render._simplified(Part, 30000), len(Part.mesh.faces)
    assert len(small[1]) == budget  # within the budget: the mesh as it is


def test_cli_library_plan_plays_a_correct_order(tmp_path):
    """`library plan`: the ground truth's order played through the env, scored by the
    reward, written as `assemble` writes a policy's plan (no training curves)."""
    out = tmp_path / "plan"
    args = ["library", "plan", FURNITURE, "--n-points", "2000", "--seed", "3", "--out", str(out)]
    result = CliRunner().invoke(cli_app, args)
    assert result.exit_code == 0, result.output
    plan = load_plan(out / "plan.json")
    assert plan.furniture == FURNITURE and plan.sr_a and plan.ended_by == "complete"
    assert all(s.attached and s.correct for s in plan.steps)
    assert (
        len(plan.steps)
        == AssemblyEnv(furniture=FURNITURE, encoder="descriptor").furniture.n_parts - 1
    )
    assert "the ground truth chose every action" in " ".join(result.output.split())
    assert sorted(p.name for p in out.iterdir()) == [
        "measures.png",
        "plan.json",
        "steps",
        "steps.png",
    ]
    # the same seed, the same order; another seed may pick another
    again = CliRunner().invoke(cli_app, [*args[:-1], str(tmp_path / "again")])
    assert again.exit_code == 0
    assert [s.action for s in load_plan(tmp_path / "again" / "plan.json").steps] == [
        s.action for s in plan.steps
    ]


def test_cli_library_plan_errors_exit_2_and_write_nothing(tmp_path, monkeypatch):
    import assemblerl.oracle

    runner, app, out = CliRunner(), cli_app, tmp_path / "plan"
    for args, fragment in (
        (["--reward", "nope"], "unknown reward 'nope'"),
        (["--seed", "-1"], "--seed"),
        (["--n-points", "3"], "n_points"),
    ):
        result = runner.invoke(app, ["library", "plan", FURNITURE, *args, "--out", str(out)])
        assert result.exit_code == 2 and fragment in result.output, result.output
    result = runner.invoke(app, ["library", "plan", "proc_nosuch_s0", "--out", str(out)])
    assert result.exit_code == 2 and "unknown furniture 'proc_nosuch_s0'" in result.output
    monkeypatch.setattr(assemblerl.oracle, "correct_sequences", lambda *a, **k: iter(()))
    result = runner.invoke(app, ["library", "plan", FURNITURE, "--out", str(out)])
    assert result.exit_code == 2
    assert "the ground truth accepts no complete assembly from the seed" in result.output
    assert not out.exists()
