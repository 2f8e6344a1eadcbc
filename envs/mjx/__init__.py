"""Environments simulated with MuJoCo MJX (`mujoco-mjx`). Their modules import mujoco only when
an environment is built, so `import envs` works without it; building one without it raises
`MissingMuJoCo` (an ImportError, and a ValueError so that the command line reports it in one line)."""
from __future__ import annotations


class MissingMuJoCo(ImportError, ValueError):
    """An MJX environment was built where mujoco or mujoco-mjx is not installed."""


def import_mjx(env_name: str):
    """(mujoco, mujoco.mjx), or MissingMuJoCo saying what to install."""
    import contextlib
    import io
    import sys

    out = io.StringIO()
    try:
        # mujoco-mjx >= 4 prints (to stdout) that it found no Warp, which the JAX implementation
        # used here does not need: keep that out of the command line's output, pass the rest on.
        with contextlib.redirect_stdout(out):
            import mujoco
            from mujoco import mjx
    except ImportError as e:
        raise MissingMuJoCo(f"environment {env_name!r} needs MuJoCo MJX, which is not installed ({e}): "
                            f"pip install mujoco-mjx (or pip install 'qdjax[mjx]')", name="mujoco") from e
    finally:
        noise = ("Failed to import warp:", "Failed to import mujoco_warp:")
        sys.stdout.write("".join(line for line in out.getvalue().splitlines(True) if not line.startswith(noise)))
    return mujoco, mjx
