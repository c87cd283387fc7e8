"""``vrirl fit --gym ENV_ID --demos ...`` with the real libraries: FrozenLake's own model,
demonstrations sampled in the environment and saved as imitation Trajectories (a pickle)
or as a Minari dataset, and the one-line errors."""

from __future__ import annotations

import json
import pickle
import sys

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium", reason="the gym extra is not installed")
pytest.importorskip("imitation", reason="the imitation extra is not installed")

from imitation.data.types import Trajectory  # noqa: E402

from vrirl import value_iteration  # noqa: E402
from vrirl.cli import main  # noqa: E402
from vrirl.interop import from_gymnasium  # noqa: E402
from vrirl.solvers import greedy_policy  # noqa: E402

ENV = "FrozenLake-v1"


def _episodes(n: int, seed: int = 0):
    """``n`` episodes of a near-optimal Boltzmann policy in slippery FrozenLake:
    ``(observations, actions, rewards, terminated)`` each."""
    env = gym.make(ENV)
    lake = from_gymnasium(env, gamma=0.9)
    _, q = value_iteration(lake.mdp, lake.reward)
    policy = torch.softmax(100.0 * q, -1).numpy()
    rng = np.random.default_rng(seed)
    out = []
    for ep in range(n):
        obs, _ = env.reset(seed=seed + ep)
        observations, actions, rewards = [obs], [], []
        while True:
            a = int(rng.choice(4, p=policy[obs]))
            obs, rew, terminated, truncated, _ = env.step(a)
            observations.append(obs)
            actions.append(a)
            rewards.append(rew)
            if terminated or truncated:
                break
        out.append((observations, actions, rewards, terminated))
    return lake, q, out


def _pickle(path, episodes) -> None:
    trajectories = [
        Trajectory(obs=np.array(o), acts=np.array(a), infos=None, terminal=t)
        for o, a, _, t in episodes
    ]
    with open(path, "wb") as fh:
        pickle.dump(trajectories, fh)


def _fit(tmp_path, demos, *extra: str) -> tuple[int, dict, dict]:
    out = tmp_path / "run"
    argv = ["fit", "--gym", ENV, "--demos", str(demos), "--quiet", "--device", "cpu"]
    argv += ["--threads", "1"]
    code = main([*argv, "--out", str(out), *extra])
    if code:
        return code, {}, {}
    with np.load(out / "arrays.npz") as arrays:
        return code, json.loads((out / "metrics.json").read_text()), dict(arrays)


def test_fit_from_imitation_trajectories_plans_optimally(tmp_path):
    lake, q_opt, episodes = _episodes(300)
    demos = tmp_path / "trajectories.pkl"
    _pickle(demos, episodes)
    code, metrics, arrays = _fit(tmp_path, demos, "--steps", "200", "--hidden", "32")
    assert code == 0
    assert (metrics["n_states"], metrics["n_actions"]) == (16, 4)
    assert {"pearson", "epic", "evd", "nll"} <= set(metrics)  # FrozenLake pays on arrival
    assert metrics["config"]["gym"] == ENV and metrics["config"]["gamma"] is None
    # Planning with the recovered reward on the model (terminal mask and all) is optimal.
    _, q = value_iteration(lake.mdp, torch.from_numpy(arrays["r"]).double())
    live = ~lake.terminal
    assert bool((greedy_policy(q) == greedy_policy(q_opt))[live].all())
    assert metrics["evd"] == pytest.approx(0.0, abs=1e-9)


def test_fit_from_a_minari_dataset(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari", reason="the minari extra is not installed")
    pytest.importorskip("h5py", reason="minari's hdf5 storage is not installed")
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    _, _, episodes = _episodes(20, seed=1)
    buffers = [
        EpisodeBuffer(
            id=i,
            observations=o,
            actions=a,
            rewards=r,
            terminations=[False] * (len(a) - 1) + [t],
            truncations=[False] * (len(a) - 1) + [not t],
            infos={},
        )
        for i, (o, a, r, t) in enumerate(episodes)
    ]
    minari.create_dataset_from_buffers(
        "vrirl/frozenlake/expert-v0",
        buffers,
        env=gym.make(ENV),
        eval_env=gym.make(ENV).spec,
        algorithm_name="Boltzmann on Q*",
        author="vrirl tests",
        author_email="tests@example.invalid",
        code_permalink="https://example.invalid/vrirl",
        description="FrozenLake episodes for vrirl's CLI tests",
        ref_min_score=0.0,
        ref_max_score=1.0,
    )
    folder = tmp_path / "datasets" / "vrirl" / "frozenlake" / "expert-v0"
    code, metrics, arrays = _fit(tmp_path, folder, "--steps", "20", "--gamma", "0.95")
    assert code == 0
    assert metrics["config"]["gamma"] == 0.95 and arrays["q"].shape == (16, 4)
    # The report's NLL is over every demonstrated step of the dataset: the fit read each
    # recorded episode whole (a reader dropping a step or an episode shows here).
    n_steps = sum(len(a) for _, a, _, _ in episodes)
    assert np.isfinite(metrics["nll"]) and n_steps > 20
    assert metrics["demo_moves"]["checked"] == n_steps
    assert metrics["demo_moves"]["zero_probability"] == 0  # the model's own moves
    from vrirl.experiments.fit import load_demos

    states, actions = load_demos(folder)
    assert [s.tolist() for s in states] == [list(o) for o, _, _, _ in episodes]
    assert [a.tolist() for a in actions] == [list(a) for _, a, _, _ in episodes]


def _one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_bad_environments_and_demonstrations_are_one_line_errors(tmp_path, capsys, monkeypatch):
    _, _, episodes = _episodes(3)
    good = tmp_path / "good.pkl"
    _pickle(good, episodes)
    out = ["--quiet", "--out", str(tmp_path / "o")]
    err = _one_line_error(capsys, ["fit", "--gym", "Nope-v0", "--demos", str(good), *out])
    assert "--gym Nope-v0: no such gymnasium environment" in err
    err = _one_line_error(capsys, ["fit", "--gym", "CartPole-v1", "--demos", str(good), *out])
    assert "--gym CartPole-v1:" in err and "env.unwrapped.P" in err
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"not a pickle")
    err = _one_line_error(capsys, ["fit", "--gym", ENV, "--demos", str(bad), *out])
    assert "bad.pkl: not a readable pickle of imitation Trajectories" in err
    wrong = tmp_path / "wrong.pkl"
    wrong.write_bytes(pickle.dumps({"obs": [0, 1]}))
    err = _one_line_error(capsys, ["fit", "--gym", ENV, "--demos", str(wrong), *out])
    assert "wrong.pkl: expected a pickled list of imitation Trajectories, got a dict" in err
    err = _one_line_error(capsys, ["fit", "--gym", ENV, "--demos", str(tmp_path / "no.pkl"), *out])
    assert "no.pkl: no such file" in err
    err = _one_line_error(capsys, ["fit", "--demos", str(good), "--gamma", "0.5", *out])
    assert "--mdp (or --gym)" in err
    mdp = tmp_path / "m.npz"
    from_gymnasium(gym.make(ENV)).mdp.to_npz(str(mdp))
    err = _one_line_error(
        capsys, ["fit", "--mdp", str(mdp), "--demos", str(good), "--gamma", "0.5", *out]
    )
    assert "--gamma only with --gym" in err
    err = _one_line_error(
        capsys, ["fit", "--mdp", str(mdp), "--gym", ENV, "--demos", str(good), *out]
    )
    assert "give --gym or --mdp, not both" in err
    # Without the gym extra: one line naming it.
    for name in list(sys.modules):
        if name == "gymnasium" or name.startswith("gymnasium."):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "gymnasium", None)
    err = _one_line_error(capsys, ["fit", "--gym", ENV, "--demos", str(good), *out])
    assert 'needs gymnasium: pip install "vrirl[gym]"' in err


def test_an_imitation_dataset_directory_reads_as_its_trajectories(tmp_path):
    import warnings

    from imitation.data import serialize

    from vrirl.experiments.fit import load_demos

    _, _, episodes = _episodes(4, seed=2)
    trajectories = [
        Trajectory(obs=np.array(o), acts=np.array(a), infos=None, terminal=t)
        for o, a, _, t in episodes
    ]
    with warnings.catch_warnings():  # jsonpickle's notice about its next major version
        warnings.simplefilter("ignore", DeprecationWarning)
        serialize.save(tmp_path / "ds", trajectories)
    states, actions = load_demos(tmp_path / "ds")
    assert [s.tolist() for s in states] == [list(o) for o, _, _, _ in episodes]
    assert [a.tolist() for a in actions] == [list(a) for _, a, _, _ in episodes]
