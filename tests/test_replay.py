"""Episode replay: the recorder holds the env's own positions, masks and advisories at every step; a loss of
separation is recorded (and drawn in red) on the frame of the step it happened in, for exactly the pairs and
aircraft the env counted; the command writes a valid PNG, an animated GIF and the events JSON, the same
episode for the same arguments; bad input is one `error:` line, exit code 2."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from atc_torchrl import make_env
from atc_torchrl.evaluation.recording import NO_ACTION, events, record
from atc_torchrl.evaluation.recording_figures import LOS_COLOR, FrameArtist, gif_frames
from atc_torchrl.evaluation.rollout import ConstantPolicy
from atc_torchrl.models import RandomPolicy
from atc_torchrl.commands.replay import main
from atc_torchrl.utils.seeding import derive_seed

ROOT = Path(__file__).resolve().parents[1]
SHORT = {"arrival_min_s": 36, "arrival_max_s": 60}  # case A, 6 aircraft: ~90-190 steps
ARGS = ["case=A", "aircraft=6", "env.arrival_min_s=36", "env.arrival_max_s=60", "dpi=30", "progress=false"]
HOLD_LOS_SEED = 2  # always-hold on case A, SHORT, env seed derive_seed(2, "replay"): aircraft 3 in LOS with 2 and 4


def _env(seed: int):
    return make_env(case="A", aircraft=6, num_envs=1, seed=derive_seed(seed, "replay"), **SHORT)


@pytest.fixture(scope="module")
def hold_episode():
    return record(_env(HOLD_LOS_SEED), ConstantPolicy(1))


def test_recorded_positions_masks_and_advisories_are_the_envs():
    ep = record(_env(0), RandomPolicy(seed=5))
    env, policy = _env(0), RandomPolicy(seed=5)  # the same episode played again, read from the observation
    td, f = env.reset(), 0
    while True:
        mask = td.get(("agents", "mask"))[0].numpy()
        np.testing.assert_array_equal(ep.active[f], mask)
        np.testing.assert_array_equal(ep.position[f][mask], td.get(("agents", "position"))[0].numpy()[mask])
        if bool(td["done"]):
            break
        td = policy(td)
        action = td.get(("agents", "action"))[0].numpy()
        np.testing.assert_array_equal(ep.action[f], np.where(mask, action, NO_ACTION))
        td, f = env.step(td)["next"], f + 1
    assert f == ep.steps == int(td["stats", "steps"]) and not ep.active[-1].any()  # all have left
    assert ep.stats == {k: int(v) for k, v in td["stats"].items()}
    assert ep.score[-1] == ep.stats["score"] and (ep.action[-1] == NO_ACTION).all()
    # headings: unit vectors along the travelled direction (the step's displacement where an aircraft moved)
    on = ep.active[:-1] & ep.active[1:]
    move = (ep.position[1:] - ep.position[:-1])[on]
    np.testing.assert_allclose(np.linalg.norm(ep.heading[:-1][on], axis=-1), 1.0, atol=1e-5)
    assert (np.einsum("nk,nk->n", move, ep.heading[:-1][on]) > 0.95 * np.linalg.norm(move, axis=-1)).all()


def test_a_loss_of_separation_is_recorded_where_the_env_counted_it(hold_episode):
    ep = hold_episode
    assert ep.stats["los_pairs"] == 3 and ep.stats["los_aircraft"] == 5, ep.stats  # the scripted situation
    assert len(ep.los_pairs) == ep.stats["los_pairs"] and ep.los_new.sum() == ep.stats["los_aircraft"]
    assert ep.los_aircraft[-1] == ep.stats["los_aircraft"]
    # the closest approaches recomputed from the recorded positions put exactly these pairs under 3 nm, each in
    # the step that ends at its frame, and both aircraft leave (on_los=remove) at that frame
    under = np.argwhere(np.triu(ep.closest < ep.los_nm, 1))
    first = {(i, j): f + 1 for f, i, j in under[::-1]}  # the earliest step of each pair
    assert sorted((f, i, j) for (i, j), f in first.items()) == sorted(ep.los_pairs)
    for f, i, j in ep.los_pairs:
        assert ep.los_new[f, [i, j]].all() and ep.active[f - 1, [i, j]].all() and not ep.active[f, [i, j]].any()
    ev = events(ep, near_nm=5.0)
    assert [(e["step"], *e["aircraft"]) for e in ev["los"]] == ep.los_pairs
    assert all(e["closest_nm"] < ep.los_nm for e in ev["los"]) and all(e["routes"][0] != e["routes"][1] for e in ev["los"])
    assert all(ep.los_nm <= e["closest_nm"] < 5.0 for e in ev["near"])


def _red_points(art) -> np.ndarray:
    """The points a frame draws as opaque red markers (the LOS of its step; earlier ones are faded)."""
    from matplotlib.collections import PathCollection
    from matplotlib.colors import to_rgba

    red = [np.asarray(a.get_offsets()) for a in art.dynamic if isinstance(a, PathCollection)
           and len(a.get_facecolor()) and np.allclose(a.get_facecolor(), to_rgba(LOS_COLOR))]
    return np.concatenate(red) if red else np.zeros((0, 2))


def test_the_frame_of_a_loss_of_separation_draws_both_aircraft_in_red(hold_episode):
    ep = hold_episode
    f, i, j = ep.los_pairs[0]
    assert f in gif_frames(ep, every=1000)  # never skipped, whatever the stride
    art = FrameArtist(ep, "test", near_nm=5.0, width_in=3.0)
    art.draw(f)
    lost = np.nonzero(ep.los_new[f])[0]  # on_los=remove: the aircraft of this step's pairs are those flagged now
    assert {i, j} <= set(lost.tolist()) == {s for g, a, b in ep.los_pairs if g == f for s in (a, b)}
    np.testing.assert_allclose(np.sort(_red_points(art), 0), np.sort(ep.position[f, lost], 0), atol=1e-4)
    art.draw(f - 1)  # the step before: both still flying, nothing red
    assert len(_red_points(art)) == 0 and ep.active[f - 1, [i, j]].all()


def _run(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out.strip().splitlines(), cap.err.strip().splitlines()


def test_the_command_writes_a_png_a_gif_and_the_events(tmp_path, capsys):
    rc, out, _ = _run(["policy=hold", f"seed={HOLD_LOS_SEED}", f"out={tmp_path}", "every=40", *ARGS], capsys)
    assert rc == 0
    r = json.loads(out[-1])
    files = {k: Path(v) for k, v in r["files"].items()}
    assert files["gif"].parent == tmp_path and files["png"].name == f"replay_A_6_seed{HOLD_LOS_SEED}.png"
    with Image.open(files["png"]) as im:
        im.verify()
        assert im.format == "PNG"
    with Image.open(files["gif"]) as im:
        assert im.format == "GIF" and im.n_frames == r["gif_frames"] > 1
    assert r["gif_frames"] == len({*range(0, r["steps"] + 1, 40), *(e["step"] for e in r["events"]["los"]), r["steps"]})
    assert json.loads(files["json"].read_text()) == r
    assert r["env_seed"] == derive_seed(HOLD_LOS_SEED, "replay") and r["stats"]["los_pairs"] == 3
    assert len(r["events"]["los"]) == r["stats"]["los_pairs"]


def test_the_same_arguments_replay_the_same_episode_with_a_checkpoint(tiny_checkpoint, tmp_path, capsys):
    args = [f"checkpoint={tiny_checkpoint}", "mode=sampled", "seed=4", "gif=false", *ARGS]
    runs = [json.loads(_run([*args, f"out={tmp_path / str(k)}"], capsys)[1][-1]) for k in range(2)]
    assert runs[0]["mode"] == "sampled" and runs[0]["case"] == "A" and "gif" not in runs[0]["files"]
    assert runs[0]["stats"] == runs[1]["stats"] and runs[0]["events"] == runs[1]["events"]
    assert runs[0]["stats"]["speed_changes"] > 0  # the network, not a scripted policy, flew it


@pytest.mark.parametrize("argv, says", [
    (["policy=hold", "case=Q"], "unknown case 'Q'"),
    (["checkpoint=/nonexistent/x.pt"], "no such file"),
    (["policy=hold", "mode=sampled"], "one mode only"),
    (["policy=hold", "every=0"], "every = 0"),
    (["policy=hold", "nope=1"], "nope"),
    (["policy=fly"], "policy = 'fly'"),
])
def test_bad_input_is_one_error_line(argv, says, tmp_path, capsys):
    rc, out, err = _run([*argv, f"out={tmp_path}"], capsys)
    assert rc == 2 and out == [] and len(err) == 1 and err[0].startswith("error: ") and says in err[0], err


def test_bad_input_in_a_real_process_is_one_error_line_and_exit_2(tmp_path):
    """`python -m atc_torchrl replay` as a user runs it: exit code 2 and one `error:` line, nothing else on
    stderr (no import-time warning or banner), nothing on stdout."""
    r = subprocess.run([sys.executable, "-m", "atc_torchrl", "replay", "policy=hold", "case=Q", f"out={tmp_path}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert (r.returncode, r.stdout) == (2, ""), r.stderr[-2000:]
    assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith("error: ") and "unknown case 'Q'" in r.stderr


def test_an_unwritable_out_folder_is_one_error_line_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    rc, out, err = _run(["policy=hold", f"out={blocker / 'replay'}", *ARGS], capsys)
    assert rc == 2 and out == [] and [e for e in err if e.startswith("error: ")] == err[-1:]
    assert "cannot create the output folder" in err[-1] and "out=" in err[-1]
    assert not any("recording" in e for e in err)
