"""Reward transfer: the changes of the dynamics, behaviour cloning, and ``vrirl transfer``
end to end on a small grid (the paper's grid is measured by the README's command)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from vrirl.cli import main
from vrirl.envs import ObjectGrid
from vrirl.envs.changes import added_slip, blocked_moves, random_actions, without_actions
from vrirl.experiments import transfer as transfer_mod
from vrirl.experiments.fit import InputError
from vrirl.experiments.transfer import (
    TransferConfig,
    _Source,
    behaviour_cloning,
    change_list,
    evaluate_change,
    normalised_return,
    run_transfer,
)
from vrirl.mdp import TabularMDP
from vrirl.solvers import greedy_policy, policy_evaluation, value_iteration

SMALL = dict(dims=2, size=6, n_objects=3, trajectories=1500, length=10, beta=5.0)


def test_added_slip_is_the_grids_own_slip():
    still = ObjectGrid(dims=2, size=4, n_objects=2, seed=1)
    slippery = ObjectGrid(dims=2, size=4, n_objects=2, slip=0.2, seed=1)
    changed = added_slip(still.mdp, 0.2)
    assert changed.n_successors == 2
    assert torch.allclose(changed.to_dense(), slippery.mdp.to_dense(), atol=1e-7)
    with pytest.raises(ValueError, match=r"slip: expected a probability in \[0, 1\)"):
        added_slip(still.mdp, 1.0)


def test_blocked_moves_stay_put_and_the_rest_is_unchanged():
    grid = ObjectGrid(dims=2, size=5, n_objects=2, slip=0.1, seed=0)
    changed, blocked = blocked_moves(grid.mdp, 0.1, seed=3)
    before, after = grid.mdp.to_dense(), changed.to_dense()
    own = torch.arange(25)
    stays = before[own, :, own]  # P(s | s, a) [S, A]
    n_moves = int((stays < 1 - 1e-6).sum())
    assert int(blocked.sum()) == round(0.1 * n_moves)
    assert bool((stays[blocked] < 1).all())  # only moves are blocked
    assert torch.equal(
        after[blocked], torch.eye(25, dtype=torch.float64)[own[:, None].expand(-1, 9)][blocked]
    )
    assert torch.equal(after[~blocked], before[~blocked])
    again, same = blocked_moves(grid.mdp, 0.1, seed=3)
    assert torch.equal(same, blocked) and torch.equal(again.to_dense(), after)


def test_without_actions_keeps_the_others_in_order():
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    removed = random_actions(9, 0.25, seed=0)
    assert len(removed) == 2 and removed == sorted(set(removed))
    changed, kept = without_actions(grid.mdp, removed)
    assert kept == [a for a in range(9) if a not in removed]
    assert torch.equal(changed.successors, grid.mdp.successors[:, kept])
    assert len(random_actions(3, 1.0)) == 2  # one action always stays
    with pytest.raises(ValueError, match="every action would be removed"):
        without_actions(grid.mdp, range(9))


def test_behaviour_cloning_counts_and_falls_back_to_the_nearest_state():
    # Three states on a line (features 0, 1, 5); state 1 has no demonstrations and is
    # nearest to state 0, whose frequencies it takes.
    mdp = TabularMDP(np.zeros((3, 2, 1), int), np.ones((3, 2, 1)), [[0.0], [1.0], [5.0]], 0.9)
    states = torch.tensor([0, 0, 0, 0, 2, 2])
    actions = torch.tensor([0, 1, 1, 1, 0, 0])
    policy, n_fallback = behaviour_cloning(states, actions, mdp)
    assert n_fallback == 1
    assert policy.tolist() == [[0.25, 0.75], [0.25, 0.75], [1.0, 0.0]]


def test_normalised_return_and_the_change_names():
    assert normalised_return(5.0, 1.0, 9.0) == 0.5
    assert np.isnan(normalised_return(1.0, 2.0, 2.0))
    assert change_list("none, slip+blocked") == ("none", "slip+blocked")
    with pytest.raises(ValueError, match="expected changes from"):
        change_list("slip+wind")


def _user_files(grid: ObjectGrid, folder):
    """A user's source MDP (with its true reward) and demonstrations as .npz files."""
    source, demos = folder / "s.npz", folder / "d.npz"
    np.savez(
        source,
        **{k: v.numpy() for k, v in grid.mdp.arrays().items() if k != "gamma"},
        gamma=grid.gamma,
        true_reward=grid.reward.numpy(),
    )
    states, actions = grid.sample_demos(300, 8, 5.0, seed=0)
    np.savez(demos, states=states.numpy(), actions=actions.numpy())
    return source, demos


def test_a_target_file_equals_the_same_change_made_in_place(tmp_path):
    """A user's source, demonstrations and second MDP through the files: the change
    'target' with the slipped model as the file gives the numbers of the change 'slip'."""
    grid = ObjectGrid(dims=2, size=5, n_objects=3, seed=2)
    source, demos = _user_files(grid, tmp_path)
    target = tmp_path / "t.npz"
    added_slip(grid.mdp, 0.2).to_npz(str(target))
    cfg = TransferConfig(
        source=source,
        demos=demos,
        target=target,
        changes=("slip", "target"),
        baselines=(),
        hidden=(16,),
        steps=100,
        device="cpu",
    )
    run = run_transfer(cfg)
    slip, other = run.metrics["changes"]["slip"], run.metrics["changes"]["target"]
    for method, value in slip["returns"].items():
        assert other["returns"][method] == pytest.approx(value, rel=1e-9, abs=1e-9), method
    # The anchors of the normalisation, computed here apart from the run: the optimal and
    # the uniform policy's returns on the slipped model from the uniform start.
    slipped = added_slip(grid.mdp, 0.2)
    _, q = value_iteration(slipped, grid.reward)
    uniform = torch.full((25, 9), 1.0 / 9, dtype=torch.float64)
    j_opt = float(policy_evaluation(slipped, grid.reward, greedy_policy(q)).mean())
    j_uniform = float(policy_evaluation(slipped, grid.reward, uniform).mean())
    assert other["returns"]["optimal"] == pytest.approx(j_opt, rel=1e-9)
    assert other["returns"]["uniform"] == pytest.approx(j_uniform, rel=1e-9)
    assert j_opt - j_uniform > 0.1  # a span the normalised returns can be read against
    assert run.metrics["skipped"] == {}


def test_a_target_where_every_policy_is_as_good_has_no_normalised_return(tmp_path):
    """The uniform policy was built in float32, whose rows sum to 1 + 3e-8: its return
    then missed the optimum's by 2e-6, and a target where every action moves alike (every
    policy equally good) reported every method as exactly optimal instead of nan."""
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    source, demos = _user_files(grid, tmp_path)
    mdp = grid.mdp
    same = TabularMDP(
        mdp.successors[:, :1].repeat(1, mdp.n_actions, 1),
        mdp.probs[:, :1].repeat(1, mdp.n_actions, 1),
        mdp.features,
        mdp.gamma,
    )
    target = tmp_path / "same.npz"
    same.to_npz(str(target))
    cfg = TransferConfig(source=source, demos=demos, target=target, changes=("target",),
                         baselines=(), hidden=(4,), steps=5, device="cpu")  # fmt: skip
    row = run_transfer(cfg).metrics["changes"]["target"]
    assert row["returns"]["uniform"] == pytest.approx(row["returns"]["optimal"], abs=1e-12)
    assert all(math.isnan(v) for v in row["normalised"].values()), row["normalised"]


def test_vrirl_transfer_on_a_small_grid(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["transfer", "--dims", "2", "--size", "6", "--objects", "3", "--trajectories", "1500"]
    argv += ["--hidden", "32", "--steps", "400", "--baseline-steps", "60", "--threads", "1"]
    assert main([*argv, "--device", "cpu", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    changes = metrics["changes"]
    assert list(changes) == ["none", "slip", "blocked", "slip+blocked", "removed", "start"]
    for name, result in changes.items():
        norm = result["normalised"]
        assert set(norm) == {
            "optimal",
            "uniform",
            "vr_irl",
            "maxent",
            "deep_maxent",
            "bc",
            "bc_greedy",
        }
        returns = result["returns"]
        # A span between the uniform policy and the optimum to normalise by (the smallest
        # measured is 4.07), and the re-planned VR reward near the optimum (0.993 at the
        # least measured, seed 0) and above behaviour cloning (0.72 at the most).
        assert returns["optimal"] - returns["uniform"] > 1.0, name
        assert norm["vr_irl"] >= 0.98 and norm["vr_irl"] > norm["bc"] + 0.1, name
        # Nothing beats the optimum of the true reward (to policy-evaluation round-off).
        assert max(norm.values()) <= 1.0 + 1e-8, name
    assert changes["removed"]["n_actions"] == 7  # 2 of the 9 moves removed
    target = metrics["target"]
    assert target["change"] == "slip+blocked"
    assert target["vr_irl"] >= 0.95 and target["vr_irl"] > target["bc"] and target["reached"]
    assert metrics["fits"]["vr_irl"]["pearson"] > 0.8
    assert "sup-norm change below 1e-10" in metrics["evaluation"]
    for name in ("transfer.png", "arrays.npz", "model.pt"):
        assert (out / name).stat().st_size > 0
    assert "target (slip+blocked)" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        (["--changes", "slip+wind"], "argument --changes: expected changes from"),
        (["--changes", "target"], "--target the change 'target' needs a second MDP"),
        (["--demos", "d.npz"], "--demos d.npz: only with --source"),
        (["--source", "nope.npz", "--demos", "d.npz"], "--source nope.npz: no such file"),
        (["--baselines", "gail"], "argument --baselines: expected baselines from"),
        (["--size", "1"], "--size: expected at least 2 cells"),
        # Options the run would not use are refused by name, not silently ignored.
        (["--target", "t.npz"], "--target: only with the change 'target'"),
        (["--source", "s.npz", "--slip", "0.1"], "--slip: only for the built-in grid"),
        (["--source", "s.npz", "--trajectories", "9"], "--trajectories: only for"),
        # A repeat ran one change or baseline once and reported it once; 0 started at 1 state.
        (["--changes", "none,none"], "argument --changes: none is given twice"),
        (["--baselines", "maxent,maxent"], "argument --baselines: maxent is given twice"),
        (["--start-fraction", "0"], "argument --start-fraction: expected a number in (0, 1)"),
    ],
)
def test_bad_arguments_are_one_line_errors(extra, fragment, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) if fragment.startswith("argument") else _nothing():
        code = main(["transfer", *extra, "--quiet", "--out", str(tmp_path / "o")])
        assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0], err


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_the_training_options_given_reach_the_fit(monkeypatch):
    """--steps, --lr and --optimizer, where given, are the VR fit's (``Training.given``,
    one for every IRL experiment): transfer's fit once ran Adam whatever --optimizer said."""
    import vrirl.experiments.transfer as transfer_mod

    seen: list[dict] = []
    real = transfer_mod.fit_irl

    def recording(*args, **kwargs):
        seen.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(transfer_mod, "fit_irl", recording)
    cfg = TransferConfig(
        dims=2, size=3, n_objects=1, trajectories=40, changes=("slip",), baselines=(),
        hidden=(8,), steps=3, lr=0.3, optimizer="kfac", device="cpu", holdout=0.0,
    )  # fmt: skip
    run_transfer(cfg)
    assert [(k["steps"], k["lr"], k["optimizer"]) for k in seen] == [(3, 0.3, "kfac")]
    assert TransferConfig().given() == {}


def test_a_transfer_report_that_fails_to_write_keeps_the_previous_model(tmp_path, capsys):
    """model.pt was saved outside the report's group: a failed write replaced it."""
    out = tmp_path / "run"
    argv = ["transfer", "--dims", "2", "--size", "4", "--objects", "2", "--trajectories", "50"]
    argv += ["--hidden", "8", "--steps", "10", "--baseline-steps", "5", "--changes", "none"]
    argv += ["--threads", "1", "--quiet", "--device", "cpu", "--out", str(out)]
    assert main(argv) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    (out / "transfer.png").unlink()
    (out / "transfer.png").mkdir()
    capsys.readouterr()
    assert main([*argv, "--seed", "3"]) == 2
    assert "transfer.png: cannot write" in capsys.readouterr().err
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert after == {k: v for k, v in before.items() if k != "transfer.png"}


def test_the_target_change_is_known_by_its_parts_in_either_order(tmp_path):
    # "blocked+slip" is the MDP of "slip+blocked": its target line was silently missing.
    grid = ObjectGrid(dims=2, size=5, n_objects=3, seed=2)
    source, demos = _user_files(grid, tmp_path)
    got = {}
    for order in ("slip+blocked", "blocked+slip"):
        cfg = TransferConfig(source=source, demos=demos, changes=(order,), baselines=(),
                             hidden=(16,), steps=50, device="cpu")  # fmt: skip
        got[order] = run_transfer(cfg).metrics
    for order, metrics in got.items():
        assert metrics["target"]["change"] == order
    a, b = (got[o]["target"]["vr_irl"] for o in ("slip+blocked", "blocked+slip"))
    assert a == pytest.approx(b, rel=1e-9)


def test_removing_from_a_one_action_model_says_so():
    # random_actions keeps one action, so with one action the change is always none.
    from vrirl.experiments.fit import InputError
    from vrirl.experiments.transfer import _removed_actions

    with pytest.raises(InputError, match="the model has one action"):
        _removed_actions(TransferConfig(removed=0.5), 1)
    # Every action asked for: random_actions would keep one, removing less than asked.
    with pytest.raises(InputError, match="would remove every one"):
        _removed_actions(TransferConfig(removed=1.0), 9)
    assert len(_removed_actions(TransferConfig(removed=0.75), 9)) == 7
    assert _removed_actions(TransferConfig(removed=0.5), 4) == random_actions(4, 0.5, seed=0)


# ------------------------------------------------------ refusals before the fits, by hand
def _no_fit(monkeypatch) -> None:
    """Make any VR-IRL fit fail the test: a refusal must come before the fits."""

    def no_fit(*_args, **_kwargs):
        raise AssertionError("a fit ran before the refusal")

    monkeypatch.setattr(transfer_mod, "_fit_vr", no_fit)


TINY = ["transfer", "--dims", "2", "--size", "4", "--objects", "2", "--trajectories", "20"]
TINY += ["--length", "3", "--hidden", "4", "--steps", "2", "--baselines", "none"]
TINY += ["--threads", "1", "--quiet", "--device", "cpu"]


def _grid_target(folder, name: str, size: int = 4, **arrays) -> str:
    """The tiny CLI grid's own model (16 states, 9 actions; ``size`` cells a side) as a
    --target file, with ``arrays`` replacing or adding its arrays."""
    mdp = ObjectGrid(dims=2, size=size, n_objects=2, seed=0).mdp
    out = {k: np.asarray(v) for k, v in mdp.arrays().items()}
    out.update(arrays)
    np.savez(folder / name, **out)
    return name


@pytest.mark.parametrize(
    ("changes", "target", "extra", "fragment"),
    [
        ("none,target", None, [], "--target nope.npz: no such file"),
        ("none,target", {"true_reward": np.ones(3)}, [], "true_reward has 3 values, S=16"),
        ("none,target", {"true_reward": np.full(16, np.inf)}, [], "is not finite"),
        ("none,target", {"size": 3}, [], "has S x A = 9 x 9; the source has 16 x 9"),
        # blocked on the target file is told on that file's moves, also before the fits
        ("target+blocked", {}, ["--blocked", "1e-9"], "--blocked 1e-09 of the model's moves"),
    ],
)
def test_a_bad_target_is_refused_before_any_fit(
    changes, target, extra, fragment, tmp_path, capsys, monkeypatch
):
    """The --target file was only read by the first change that used it, after the VR fit,
    both MaxEnt fits and every earlier change: the work was thrown away."""
    monkeypatch.chdir(tmp_path)
    _no_fit(monkeypatch)
    name = "nope.npz" if target is None else _grid_target(tmp_path, "t.npz", **target)
    argv = [*TINY, "--changes", changes, "--target", name, *extra, "--out", "o"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0], err
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_blocking_every_move_is_refused_before_any_fit(tmp_path, capsys, monkeypatch):
    """--blocked 0.999 rounded to every move of a small grid: every action then stays put,
    and every normalised return was null with exit status 0 and no message."""
    _no_fit(monkeypatch)
    argv = [*TINY, "--changes", "none,blocked", "--blocked", "0.999", "--out", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--blocked 0.999 of the model's 108 moves" in err[0], err
    assert "would block every one" in err[0] and "(give less than 0.995)" in err[0]


def test_removing_all_but_one_action_is_refused():
    # One action left is the same policy for every method: every normalised return null.
    from vrirl.experiments.transfer import _removed_actions

    with pytest.raises(InputError, match=r"0\.9 of the 9 actions would leave one action"):
        _removed_actions(TransferConfig(removed=0.9), 9)
    with pytest.raises(
        InputError, match=r"would leave one action: every policy is then the same.*two actions"
    ):
        _removed_actions(TransferConfig(removed=0.5), 2)
    assert len(_removed_actions(TransferConfig(removed=0.7), 9)) == 6  # 3 left


def _chain_files(folder, terminal: list[bool], n_actions: int = 2):
    """The 3-state chain of ``_chain`` (or its first ``n_actions``) and 5 demonstrations."""
    mdp = _chain(terminal)
    source, demos = folder / "chain.npz", folder / "chain_d.npz"
    arrays = {k: np.asarray(v) for k, v in mdp.arrays().items()}
    arrays["successors"] = arrays["successors"][:, :n_actions]
    arrays["probs"] = arrays["probs"][:, :n_actions]
    np.savez(source, **arrays, true_reward=np.array([1.0, 1.0, 3.0]))
    states = np.array([[0, 1, 1]] * 5)
    np.savez(demos, states=states, actions=np.array([[1, 0]] * 5) % n_actions)
    return source, demos


def test_a_source_with_one_action_is_refused_before_any_fit(tmp_path, monkeypatch):
    """One action is every policy: eq. 9's likelihood is constant, the fit untrained, and
    every normalised return was null with exit status 0."""
    _no_fit(monkeypatch)
    source, demos = _chain_files(tmp_path, [False, False, True], n_actions=1)
    cfg = TransferConfig(source=source, demos=demos, changes=("none",), baselines=())
    with pytest.raises(InputError, match="has one action, so every policy is the same") as exc:
        run_transfer(cfg)
    assert exc.value.field == "source"


def _chain(terminal: list[bool]) -> TabularMDP:
    """States 0 - 1 - 2 on a line, gamma 0.5; action 0 stays, action 1 moves right (2
    stays at 2); ``terminal`` the mask ``[3]``."""
    succ = np.array([[[0], [1]], [[1], [2]], [[2], [2]]])
    return TabularMDP(succ, np.ones((3, 2, 1)), [[0.0], [1.0], [2.0]], 0.5, terminal=terminal)


def test_normalised_returns_by_hand_and_the_start_change_skips_terminal_states():
    """On the chain with state 2 terminal and the arrival rewards (1, 1, 3), worked out by
    hand (V = 0 on the terminal state): V* = (2.5, 3, 0); the uniform policy's V = (20/9,
    8/3, 0); the learned reward (0, 1, 0) re-planned moves right at 0 and stays at 1, true
    V = (2, 2, 0); BC (stay or move at 0, move at 1) V = (7/3, 3, 0).

    The change 'start' ranked every state by V*: the terminal state (V* = 0, lowest with
    positive rewards) became the whole start set, every return was 0 and every normalised
    return nan. It starts among the non-terminal states: here state 0 (V* 2.5 < 3)."""
    mdp = _chain([False, False, True])
    source = _Source(mdp, torch.tensor([1.0, 1.0, 3.0]), None, None, None)
    rewards = {"vr_irl": torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)}
    bc = torch.tensor([[0.5, 0.5], [0.0, 1.0], [0.5, 0.5]], dtype=torch.float64)
    right = torch.tensor([[0.0, 1.0]] * 3, dtype=torch.float64)
    cfg = TransferConfig(start_fraction=1 / 3)
    none = evaluate_change(cfg, source, "none", rewards, bc, right)
    # From the uniform start (1/3 each): the terminal state adds 0 to every return.
    assert none["returns"]["optimal"] == pytest.approx(11 / 6, abs=1e-8)
    assert none["returns"]["uniform"] == pytest.approx(44 / 27, abs=1e-8)
    assert none["returns"]["vr_irl"] == pytest.approx(4 / 3, abs=1e-8)
    assert none["normalised"]["vr_irl"] == pytest.approx(-16 / 11, abs=1e-7)
    assert none["normalised"]["bc"] == pytest.approx(8 / 11, abs=1e-7)
    start = evaluate_change(cfg, source, "start", rewards, bc, right)
    assert start["returns"]["optimal"] == pytest.approx(2.5, abs=1e-8)
    assert start["returns"]["uniform"] == pytest.approx(20 / 9, abs=1e-8)
    got = {k: start["normalised"][k] for k in ("vr_irl", "bc", "bc_greedy")}
    assert got == pytest.approx({"vr_irl": -0.8, "bc": 0.4, "bc_greedy": 1.0}, abs=1e-7)
    assert "the 1 non-terminal states of lowest optimal value" in start["description"]


def test_the_start_change_on_a_model_of_terminal_states_only_is_refused(tmp_path, monkeypatch):
    _no_fit(monkeypatch)
    source, demos = _chain_files(tmp_path, [True, True, True])
    cfg = TransferConfig(source=source, demos=demos, changes=("none", "start"), baselines=())
    with pytest.raises(ValueError, match="changes: the change 'start' starts among the non-"):
        run_transfer(cfg)


def test_a_target_where_every_policy_is_as_good_is_warned_of(tmp_path, capsys, monkeypatch):
    """A --target whose true_reward is constant gave null normalised returns with exit
    status 0 and no message (only a constant source reward was said)."""
    monkeypatch.chdir(tmp_path)
    name = _grid_target(tmp_path, "t.npz", true_reward=np.full(16, 0.5))
    argv = [*TINY, "--changes", "none,target", "--target", name, "--out", "o"]
    assert main(argv) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # the change 'none' is as it was: no line of its own
    assert err[0].startswith("vrirl transfer: warning: change 'target' (the MDP of t.npz)")
    assert "the optimal and the uniform policy have the same return (5" in err[0]
    norm = json.loads((tmp_path / "o" / "metrics.json").read_text())["changes"]["target"]
    assert all(v is None for v in norm["normalised"].values())


def test_baselines_fit_episodes_that_end_in_terminal_states_and_skip_cut_ones(tmp_path):
    """-1-padded episodes were skipped for the MaxEnt baselines as "not equal-length",
    though each ends in a terminal state, which fit_maxent now continues there; demos with
    one episode cut short elsewhere are still skipped, the reason naming it."""
    mdp = _chain([False, False, True])
    source = tmp_path / "chain.npz"
    np.savez(source, **{k: np.asarray(v) for k, v in mdp.arrays().items()},
             true_reward=np.array([1.0, 1.0, 3.0]))  # fmt: skip
    ended = np.array([[0, 1, 2, -1], [1, 2, -1, -1], [0, 0, 1, 2]] * 4)
    moves = np.array([[1, 1, -1], [1, -1, -1], [0, 1, 1]] * 4)
    np.savez(tmp_path / "ended.npz", states=ended, actions=moves)
    cut = ended.copy()
    cut[1], moves_cut = [1, 1, -1, -1], moves.copy()
    moves_cut[1] = [0, -1, -1]  # stays in 1 and stops there: cut short, not ended
    np.savez(tmp_path / "cut.npz", states=cut, actions=moves_cut)
    cfg = TransferConfig(source=source, changes=("slip",), steps=5, baseline_steps=3)
    run = run_transfer(dataclasses.replace(cfg, demos=tmp_path / "ended.npz"))
    assert run.metrics["skipped"] == {}
    assert set(run.metrics["fits"]) == {"vr_irl", "maxent", "deep_maxent"}
    run = run_transfer(dataclasses.replace(cfg, demos=tmp_path / "cut.npz"))
    assert set(run.metrics["skipped"]) == {"maxent", "deep_maxent"}
    assert "states[1]: 1 steps, fewer than the horizon 3" in run.metrics["skipped"]["maxent"]
