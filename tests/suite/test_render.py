"""`suite render`: a stored run's saved policy replayed into a GIF and a PNG of its paths, the
run's own held-out episodes; every problem one line."""

import gymnasium as gym
import pytest
from PIL import Image

from suite import render
from suite.cli import main
from suite.errors import SuiteError
from suite.store import ResultsStore
from suite.types import TaskSpec
from tests.suite.quick import TASK

TINY_SAC = ["--set", "warmup_steps=64", "--set", "batch_size=32", "--set", "actor_hidden=[16]",
            "--set", "critic_hidden=[16]"]


def _train(db, *extra):
    assert main(["run", "--task", TASK, "--algo", "sac", "--episodes", "2", "--workers", "1",
                 *TINY_SAC, "--db", str(db), *extra]) == 0


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """A store with two finished SAC runs (seeds 0 and 1) and their policies, and one whose
    run kept none."""
    folder = tmp_path_factory.mktemp("render")
    kept, plain = folder / "kept.db", folder / "plain.db"
    _train(kept, "--seeds", "0-1")
    _train(plain, "--seeds", "0", "--no-save-policy")
    return kept, plain


def _frames_expected(lengths, skip):
    """Each episode: its first frame, every skip-th step's, and its last."""
    return sum(1 + length // skip + (length % skip != 0) for length in lengths)


def test_render_writes_the_runs_held_out_episodes_as_a_gif_and_its_paths_as_a_png(
        stores, tmp_path, capsys):
    kept, _ = stores
    out = tmp_path / "media" / "sac.gif"
    assert main(["render", "--db", str(kept), "--task", TASK, "--algo", "sac", "--seed", "0",
                 "--episodes", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "these are the run's stored held-out episodes, step for step" in printed
    paths = tmp_path / "media" / "sac_paths.png"
    assert out.read_bytes()[:6] == b"GIF89a"
    assert paths.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with ResultsStore.open(kept) as store:
        run = next(run for run in store.runs() if run.key.seed == 0)
        lengths = [record.length for record in store.evals(run.run_id)[:2]]
    with Image.open(out) as gif:
        assert gif.size == (256, 256 + render.CAPTION_HEIGHT)
        assert gif.n_frames == _frames_expected(lengths, render.DEFAULT_FRAME_SKIP)
    assert out.stat().st_size < 2_000_000
    with Image.open(paths) as picture:
        assert min(picture.size) > 300
    assert f"wrote {out} (" in printed and f"wrote {paths} (" in printed


def test_every_run_can_be_named_by_its_id_and_the_default_output_is_beside_the_store(
        stores, capsys):
    kept, _ = stores
    with ResultsStore.open(kept) as store:
        run = store.runs()[1]
    assert main(["render", "--db", str(kept), "--run", str(run.run_id), "--episodes", "1",
                 "--frame-skip", "5"]) == 0
    out = render.default_output(str(kept), run)
    assert out.parent.name == "kept.db.renders" and out.exists()
    assert out.with_name(f"{out.stem}_paths.png").exists()
    assert f"seed {run.key.seed}" in capsys.readouterr().out


@pytest.mark.parametrize("arguments, message", [
    (["--run", "99"], "no run 99 in"),
    (["--task", TASK, "--algo", "sac"], "2 finished runs match"),
    (["--task", TASK, "--algo", "ppo-lag"], "no finished run of --task"),
    (["--run", "1", "--seed", "0"], "--run names one run"),
    (["--algo", "sac"], "name a run"),
    (["--run", "1", "--out", "x.avi"], "written as .gif or .mp4"),
    (["--run", "1", "--paths", "x.jpg"], "is a .png"),
    (["--run", "1", "--episodes", "0"], "--episodes must be at least 1"),
])
def test_a_bad_request_is_one_line(stores, capsys, arguments, message):
    kept, _ = stores
    assert main(["render", "--db", str(kept), *arguments]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: ") and message in error and error.count("\n") == 1


def test_a_run_without_a_saved_policy_says_how_to_get_one(stores, capsys):
    _, plain = stores
    assert main(["render", "--db", str(plain), "--run", "1"]) == 2
    error = capsys.readouterr().err
    assert "has no saved policy" in error and "--db NEW.db" in error
    assert error.count("\n") == 1


def test_no_database_is_one_line(tmp_path, capsys):
    assert main(["render", "--db", str(tmp_path / "none.db"), "--run", "1"]) == 2
    assert "no results database" in capsys.readouterr().err


def test_a_missing_encoder_names_its_install_command(stores, tmp_path, capsys, monkeypatch):
    kept, _ = stores
    monkeypatch.setattr(render, "installed", lambda module: module not in ("imageio",))
    assert main(["render", "--db", str(kept), "--run", "1", "--out",
                 str(tmp_path / "a.gif")]) == 2
    assert render.INSTALL_RENDER in capsys.readouterr().err
    monkeypatch.setattr(render, "installed", lambda module: module == "imageio")
    assert main(["render", "--db", str(kept), "--run", "1", "--out",
                 str(tmp_path / "a.mp4")]) == 2
    assert render.INSTALL_FFMPEG in capsys.readouterr().err
    assert not (tmp_path / "a.gif").exists() and not (tmp_path / "a.mp4").exists()


class FramelessEnv(gym.Env):
    """An env with no render mode at all."""

    metadata = {"render_modes": []}  # noqa: RUF012
    observation_space = gym.spaces.Box(-1.0, 1.0, shape=(1,))
    action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,))


def test_an_env_that_cannot_render_is_one_line():
    if "FramelessProbe-v0" not in gym.registry:
        gym.register(id="FramelessProbe-v0", entry_point=FramelessEnv)
    task = TaskSpec(id="frameless", env_id="FramelessProbe-v0")
    with pytest.raises(SuiteError, match="cannot render frames .*needs 'rgb_array'"):
        render.make_render_env(task, lidar=False)


def test_an_env_without_layouts_gets_no_paths_picture(tmp_path):
    task = TaskSpec(id="frameless", env_id="FramelessProbe-v0")
    written, note = render.draw_paths(task, None, [None], [None], 0, tmp_path / "p.png",
                                      title="")
    assert not written and "gives no layout and pose" in note
    assert not (tmp_path / "p.png").exists()
