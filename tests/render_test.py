"""Offscreen pictures of an ANT-MAZE episode."""

import numpy as np
import pytest
import torch
from conftest import no_offscreen_gl
from PIL import Image

from qdray.render import RenderError, render_in_subprocess
from qdray.td3 import init_actor_params

HIDDEN = (16, 16)


def _params():
    return init_actor_params(1, 29, 8, HIDDEN, torch.Generator().manual_seed(0))[0]


def test_an_episode_becomes_an_animated_gif(tmp_path):
    try:
        gif = render_in_subprocess(
            _params(), HIDDEN, tmp_path / "ep.gif", frames=5, size=64, max_episode_steps=20
        )
    except RenderError as err:
        if "no offscreen OpenGL context" in str(err):  # a machine without EGL: nothing to test
            no_offscreen_gl(str(err))
        raise
    image = Image.open(gif)
    assert image.n_frames == 5 and image.size == (64, 64)
    # The maze is drawn: a picture is not one flat colour.
    assert np.asarray(image.convert("RGB")).std() > 10


def test_no_offscreen_context_is_a_render_error(tmp_path, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    with pytest.raises(RenderError) as err:
        render_in_subprocess(
            _params(), HIDDEN, tmp_path / "ep.gif", frames=2, size=32, max_episode_steps=5
        )
    # One line, MuJoCo's own reason (here: an unknown backend).
    assert "\n" not in str(err.value) and "MUJOCO_GL: no-such-backend" in str(err.value)
    assert not (tmp_path / "ep.gif").exists()
