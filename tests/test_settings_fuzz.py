"""Any --set the command line can be given is either accepted or refused with one ValueError
that names the setting: never another exception, never a compile (hypothesis draws the keys
from the real settings of every registry entry and the values from text of every kind)."""
from __future__ import annotations

import dataclasses

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import envs  # noqa: E402
from qdjax import algorithms, cli  # noqa: E402
from qdjax import config as config_lib  # noqa: E402


def _keys(name: str) -> list[str]:
    config = algorithms.resolve(name).config
    keys = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        keys.append(f.name)
        if dataclasses.is_dataclass(value):
            keys += [f"{f.name}.{g.name}" for g in dataclasses.fields(value)]
    return keys


ENV_KEYS = sorted({f"env.{f.name}" for cls in envs.ENVIRONMENTS.values() for f in dataclasses.fields(cls) if f.init})
NAMES = sorted(algorithms.REGISTRY)
VALUES = st.one_of(
    st.sampled_from(["0", "1", "-1", "2.5", "1e9", "1e400", "nan", "inf", "-inf", "true", "false", "", ",", "1,2",
                     "1,2,3", "nan,nan,nan", "abc", "novelty,reward", "nsga2", "ucb", "learned", "None", "[1]"]),
    st.integers(-10**12, 10**12).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(max_size=8),
)


@st.composite
def setting(draw):
    name = draw(st.sampled_from(NAMES))
    env = draw(st.sampled_from(sorted(envs.ENVIRONMENTS)))
    key = draw(st.sampled_from(_keys(name) + ENV_KEYS + ["bogus", "generation.bogus", "env.bogus"]))
    return name, env, key, draw(VALUES)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(setting())
def test_any_setting_is_accepted_or_refused_with_a_value_error(drawn):
    name, env_name, key, value = drawn
    try:
        algo_items, env_params = cli.split_settings(name, env_name, [f"{key}={value}"])
        env = envs.make_env(env_name, **env_params)
        config_lib.apply_settings(algorithms.resolve(name).config, algo_items, from_text=True)
        algorithms.build(name, env, 10**6, algo_items, from_text=True)
    except ValueError as e:
        message = str(e)
        assert message and "\n" not in message.strip()
        assert key.split(".")[-1] in message or key.split(".")[0] in message or "env." in message, message


CHEAP = ["ns", "rns", "rs", "moo_nr", "serene", "me", "ns_multi"]


def _default_text(name: str, key: str) -> str:
    """The setting's current value as the command line writes it (a valid value to start from)."""
    if key.startswith("env."):
        return "3"
    value = algorithms.resolve(name).config
    for part in key.split("."):
        value = getattr(value, part)
    if dataclasses.is_dataclass(value):
        return value.kind
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value).lower()


@st.composite
def cheap_setting(draw):
    name = draw(st.sampled_from(CHEAP))
    key = draw(st.sampled_from(_keys(name) + ["env.episode_length"]))
    # Half the draws start from the valid default (so that some runs do run), half from anything.
    value = draw(st.one_of(st.just(_default_text(name, key)), VALUES))
    return name, key, value


@pytest.mark.filterwarnings("error::RuntimeWarning")  # a value that overflows a float32 / int32 constant
@settings(max_examples=12, deadline=None, derandomize=True)
@given(cheap_setting())
def test_a_generated_setting_runs_or_exits_2_with_one_line(tmp_path_factory, drawn):
    name, key, value = drawn
    out = tmp_path_factory.mktemp("fuzz") / "run"
    argv = ["run", name, "point2d", "--budget", "400", "--no-progress", "--no-plots", "--out", str(out),
            "--set", f"{key}={value}"]
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(argv)
    assert code in (0, 2), err.getvalue()
    if code == 2:
        lines = err.getvalue().strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("qdjax: error: "), err.getvalue()
    else:
        assert (out / "summary.json").exists()
        RAN.append((name, key, value))


RAN: list = []


def test_some_generated_settings_did_run():
    assert RAN, "no generated setting was accepted: the fuzz test above only tested refusals"
