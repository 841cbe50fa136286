"""detection.py: the CUSUM arithmetic on hand-computed numbers, no unexplained failure in a healthy team, the
failed agent named for every grid-world malfunction mode, and the scripts acting on the alarm."""

import json
import math
import os
import subprocess
import sys
import types

import numpy as np
import pytest

import ant_detection
import detection
import envs

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def random_play(mode, steps=4000, seed=0):
    env, rng = envs.make_gridworld(), np.random.default_rng(seed)
    env.set_malfunction("green" if mode else None, mode or "immobile")
    detector = detection.MoveDetector(4, env.n_rows, env.n_cols, threshold=10.0)
    obs = env.reset_array(seed=seed)
    for _ in range(steps):
        actions = rng.integers(5, size=4)
        next_obs, _, terminated, truncated, _ = env.step_array(actions)
        detector.step(obs, actions, next_obs)
        obs = env.reset_array() if terminated or truncated else next_obs
    return detector


def test_a_healthy_team_has_no_unexplained_failed_move():
    detector = random_play(None, steps=20000)
    assert min(detector.attempts) > 5000 and detector.failures == [0, 0, 0, 0] and max(detector.stat) == 0.0


@pytest.mark.parametrize("mode", envs.GRID_MALFUNCTIONS)
def test_every_malfunction_mode_is_pinned_on_green(mode):
    detector = random_play(mode)
    assert detector.suspect() == 3 and detector.stat[3] > 100 * max(detector.stat[:3] + [0.1])
    assert detector.crossed_at is not None and detector.crossed_at < 100  # within a few episodes of random play


def test_bernoulli_cusum_increments_by_hand():
    # p0 0.02, p1 0.5: a failure adds log(25) = 3.219, a clean move log(0.5 / 0.98) = -0.673, floored at 0
    m = detection.MoveDetector(1, 1, 2, threshold=6.0)
    right, idle = [4], [0]
    at_left = np.array([[0.0, 0.0]], np.float32)  # the agent in cell (0, 0) of a 1x2 grid
    at_right = np.array([[0.0, 1.0]], np.float32)
    m.step(at_left, right, at_left)  # tried to move right into a free cell and stayed: unexplained
    assert m.stat[0] == pytest.approx(math.log(25)) and m.failures == [1]
    m.step(at_left, right, at_right)  # a move that did what it should
    assert m.stat[0] == pytest.approx(math.log(25) + math.log(0.5 / 0.98))
    m.step(at_right, idle, at_right)  # idle: no expectation, nothing counted
    assert m.attempts == [2]
    m.step(at_left, right, at_left)
    m.step(at_left, right, at_left)
    assert m.crossed_at == 5 and m.stat[0] > 6.0  # crossed h at the fifth step seen


def test_a_contested_cell_explains_the_failure():
    # a 1x3 grid: agents at both ends move into the middle cell together; both stay, and neither is blamed
    m = detection.MoveDetector(2, 1, 3, threshold=6.0)
    obs = np.array([[0.0, 0.0, 0.0, 1.0]] * 2, np.float32)  # (row, col) scaled: agent 0 at col 0, agent 1 at col 2
    m.step(obs, [4, 3], obs)
    assert m.attempts == [0, 0] and m.stat == [0.0, 0.0]


def test_return_cusum_by_hand():
    r = detection.ReturnDetector(threshold=5.0, slack=0.5, rate=0.5, warmup=2)
    r.update(10.0)  # warm-up: mean 10, no deviation yet
    r.update(12.0)  # warm-up: mean (10 + 12) / 2 = 11, mean absolute deviation |12 - 10| = 2
    assert (r.mean, r.mad, r.stat) == (11.0, 2.0, 0.0)
    r.update(8.0)  # judged first, in units of 2 sqrt(pi / 2) = 2.5066: (11 - 8) / 2.5066 - 0.5 = 0.6968
    assert r.stat == pytest.approx(3 / (2 * math.sqrt(math.pi / 2) + 1e-3) - 0.5, rel=1e-9)
    assert (r.mean, r.mad) == (9.5, 2.5)  # rate 1/2 now: 11 - 3/2, 2 + (3 - 2)/2
    before = r.stat
    r.update(-100.0)  # a catastrophic episode counts as 3 spreads, no more: one bad episode is no proof
    assert r.stat == pytest.approx(before + 3.0 - 0.5, rel=1e-12)


def test_the_return_detector_sees_a_small_drop_despite_rare_very_bad_episodes():
    """A trained team's training return: mostly its optimum 24, a rare exploring episode at -30. A lasting drop
    to 17 is found within 30 episodes, and 5000 healthy episodes raise no alarm at the grid default h = 20."""
    rng = np.random.default_rng(0)
    healthy = np.where(rng.random(5000) < 0.02, -30.0, 24.0)
    r = detection.ReturnDetector(threshold=20.0)
    peak = 0.0
    for value in healthy:
        r.update(value)
        peak = max(peak, r.stat)
    assert peak < 10.0
    for _ in range(30):
        r.update(17.0)
        if r.stat > r.threshold:
            break
    assert r.stat > r.threshold


def test_the_detector_state_survives_a_checkpoint():
    d = detection.Detector("behaviour", list(envs.AGENTS), detection.MoveDetector(4, 4, 4, 10.0), 30.0)
    d.moves.stat, d.moves.failures, d.returns.n = [0.0, 1.0, 2.0, 3.0], [0, 1, 2, 3], 7
    e = detection.Detector("behaviour", list(envs.AGENTS), detection.MoveDetector(4, 4, 4, 10.0), 30.0)
    e.load_state_dict(json.loads(json.dumps(d.state_dict())))
    assert e.state_dict() == d.state_dict()


def test_a_script_with_detection_names_green_and_reacts_to_its_alarm(tmp_path):
    tiny = ["--total-episodes", "60", "--malfunction-episode", "30", "--eval-every", "10", "--hidden-size", "32"]
    tiny += ["--exploration-episodes", "20", "--train-iterations", "2", "--checkpoint-every", "20"]
    proc = subprocess.run(
        [sys.executable, os.path.join(REPO, "vdn_ca.py"), *tiny, "--detection", "behaviour", "--run-name", "d"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = [json.loads(line) for line in (tmp_path / "runs" / "d" / "eval.jsonl").read_text().splitlines()]
    alarms = [r for r in rows if r["kind"] == "alarm"]
    assert len(alarms) == 1 and alarms[0]["agent"] == "green" and 30 < alarms[0]["episode"] <= 35
    assert alarms[0]["crossed_at_step"] > rows[[r["kind"] for r in rows].index("test")]["global_step"]
    eps = {r["episode"]: r["epsilon"] for r in rows if r["kind"] == "eval"}
    assert eps[30] == pytest.approx(0.05) and eps[40] > 0.5  # epsilon was reset at the alarm (episode 31-35)
    assert "episode 3" in proc.stdout and "green malfunctions" in proc.stdout


def synthetic_legs(rng, gains, steps, failed=None, noisy=None, factor=0.0, std=1.0):
    """Transitions (n, steps, .) of legs whose observation changes by the executed torque through `gains` plus
    noise of std 0.1; leg `failed` executes its chosen torque times `factor`, leg `noisy` plus N(0, std^2)."""
    n, act_dim, obs_dim = gains.shape
    obs, actions = rng.normal(size=(n, steps, obs_dim)), rng.uniform(-1, 1, (n, steps, act_dim))
    executed = actions.copy()
    if failed is not None:
        executed[failed] *= factor
    if noisy is not None:
        executed[noisy] += std * rng.normal(size=(steps, act_dim))
    change = np.einsum("nsk,nke->nse", executed, gains) + 0.1 * rng.normal(size=(n, steps, obs_dim))
    return obs, actions, obs + change


def feed(detector, transitions):
    for o, a, o2 in zip(*(x.transpose(1, 0, 2) for x in transitions), strict=True):
        detector.step(o, a, o2)


def test_dynamics_detector_pins_the_leg_whose_torque_stopped_mattering():
    """Synthetic legs: each observation changes by B_i a_i plus noise; agent 1's torque then stops acting."""
    rng = np.random.default_rng(0)
    gains = rng.normal(size=(3, 2, 4))
    detector = ant_detection.DynamicsDetector(3, threshold=20.0)
    detector.fit(*synthetic_legs(rng, gains, 2000))
    feed(detector, synthetic_legs(rng, gains, 600))
    assert detector.crossed_at is None and max(detector.stat) < 20  # healthy: no alarm in 500 active steps
    feed(detector, synthetic_legs(rng, gains, 50, failed=1))
    assert detector.crossed_at is None and detector.candidate[1] == 1 and detector.candidate[0] <= 610
    restored = ant_detection.DynamicsDetector(3, threshold=20.0)  # a checkpoint while the candidate waits
    restored.load_state_dict(json.loads(json.dumps(detector.state_dict())))
    assert restored.state_dict() == detector.state_dict()
    feed(detector, synthetic_legs(rng, gains, ant_detection.CONFIRM_STEPS, failed=1))  # the refit: its gain is gone
    assert detector.crossed_by == 1 and detector.crossed_at == restored.candidate[0]
    assert abs(detector.confirmation) < 0.05 and detector.rejected == 0


def test_a_spread_crossing_that_a_refit_explains_is_rejected():
    """A leg whose torque suddenly acts 1.5x as strongly (its model outdated, the leg healthy): the error
    0.5 u lies along the torques' directions, so the spread CUSUM crosses (the effect score falls instead),
    but a refit on the next CONFIRM_STEPS steps explains it and the candidate is rejected."""
    rng = np.random.default_rng(3)
    gains = rng.normal(size=(4, 2, 5))
    detector = ant_detection.DynamicsDetector(4, threshold=20.0)
    detector.fit(*synthetic_legs(rng, gains, 3000))
    stronger = gains.copy()
    stronger[0] *= 1.5
    feed(detector, synthetic_legs(rng, stronger, 100))
    assert detector.candidate is not None and detector.candidate[1:] == (0, "spread")
    feed(detector, synthetic_legs(rng, stronger, ant_detection.CONFIRM_STEPS))
    assert (
        detector.crossed_at is None and detector.rejected == 1 and detector.confirmation < ant_detection.CONFIRM_SPREAD
    )


def test_an_effect_crossing_stands_only_if_the_refitted_torque_gain_fell():
    """A leg that keeps 60% of its torque drifts the effect CUSUM over h, but the refit on the next
    CONFIRM_STEPS steps finds its gain at 0.6 of the others' (>= CONFIRM_GAIN): rejected, both statistics
    restart. A leg that keeps 10% is confirmed with a ratio of about 0.1. With confirm_steps=0 the first
    crossing is the alarm, as before confirmation existed."""
    rng = np.random.default_rng(2)
    gains = rng.normal(size=(4, 2, 5))
    healthy = synthetic_legs(rng, gains, 3000)
    detector = ant_detection.DynamicsDetector(4, threshold=20.0)
    detector.fit(*healthy)
    feed(detector, synthetic_legs(rng, gains, 300, failed=2, factor=0.6))
    assert detector.candidate is not None and detector.candidate[1] == 2
    feed(detector, synthetic_legs(rng, gains, ant_detection.CONFIRM_STEPS, failed=2, factor=0.6))
    assert detector.crossed_at is None and detector.rejected >= 1 and 0.5 < detector.confirmation < 0.7
    detector.restart()
    feed(detector, synthetic_legs(rng, gains, 300 + ant_detection.CONFIRM_STEPS, failed=2, factor=0.1))
    assert detector.crossed_by == 2 and 0.05 < detector.confirmation < 0.15
    at_once = ant_detection.DynamicsDetector(4, threshold=20.0, confirm_steps=0)
    at_once.fit(*healthy)
    feed(at_once, synthetic_legs(rng, gains, 300, failed=2, factor=0.6))
    assert at_once.crossed_by == 2 and at_once.candidate is None


def test_dynamics_detector_finds_a_noisy_torque_by_its_spread():
    """Synthetic legs as above; agent 2's executed torque gets N(0, 1) noise on top of the chosen one. Its
    error then carries |n B|^2 along the torques' directions (q's healthy level is the error noise's, 0.01 per
    entry), so log q jumps and the spread CUSUM names it within a few steps; the noise is zero-mean, so the
    effect statistic z stays put. By hand for one step: an error that is exactly a torque error n through B
    has q = |n B|^2 in the noise's metric."""
    rng = np.random.default_rng(1)
    n, obs_dim, act_dim = 4, 6, 2
    gains = rng.normal(size=(n, act_dim, obs_dim))
    detector = ant_detection.DynamicsDetector(n, threshold=20.0)
    detector.fit(*synthetic_legs(rng, gains, 4000))
    feed(detector, synthetic_legs(rng, gains, 1000))
    assert detector.crossed_at is None and max(detector.spread_stat) < 20  # healthy: no alarm in 1000 steps
    feed(detector, synthetic_legs(rng, gains, 30, noisy=2))
    assert detector.candidate[1:] == (2, "spread") and detector.candidate[0] <= 1010 and detector.stat[2] < 20
    crossed = detector.candidate[0]
    feed(detector, synthetic_legs(rng, gains, ant_detection.CONFIRM_STEPS, noisy=2))  # no refit explains the noise
    assert detector.crossed_by == 2 and detector.crossed_at == crossed and detector.crossed_score == "spread"
    assert detector.confirmation > ant_detection.CONFIRM_SPREAD
    obs, actions = np.zeros((n, 1, obs_dim)), np.zeros((n, 1, act_dim))
    torque_error = np.array([0.3, -0.2])
    model_b = detector.model[:, obs_dim : obs_dim + act_dim]  # the fitted gains
    next_obs = obs + detector.model[:, -1][:, None] + np.einsum("k,nke->ne", torque_error, model_b)[:, None]
    q = np.exp(detector.spreads(obs, actions, next_obs))[:, 0]
    by_hand = (np.einsum("k,nke->ne", torque_error, model_b) ** 2 / detector.noise).sum(-1)
    assert q == pytest.approx(by_hand, rel=1e-6)
    detector.forget(2)
    assert detector.spread_stat == [0.0] * n and detector.ignored == [2]


class Memory:
    """The scripts' replay memory as ant_detection.refit reads it: arrays (n_agents, capacity, dim), circular."""

    def __init__(self, n, capacity, obs_dim, act_dim):
        self.capacity, self.pos, self.size = capacity, 0, 0
        self.obs, self.next_obs = np.zeros((n, capacity, obs_dim)), np.zeros((n, capacity, obs_dim))
        self.actions = np.zeros((n, capacity, act_dim))

    def add(self, transitions):
        for o, a, o2 in zip(*(x.transpose(1, 0, 2) for x in transitions), strict=True):
            self.obs[:, self.pos], self.actions[:, self.pos], self.next_obs[:, self.pos] = o, a, o2
            self.pos, self.size = (self.pos + 1) % self.capacity, min(self.size + 1, self.capacity)


@pytest.mark.parametrize("noisy", [False, True])
def test_the_window_test_names_a_noise_too_weak_for_the_spread_cusum(noisy):
    """Agent 1's torque gets a noise of std 0.04: over WINDOW_STEPS steps its spread CUSUM does not reach h
    (the mean shift per step is below the slack), but the window test at the next refit (ant_detection.refit,
    every REFIT_EVERY episodes) refits the latest WINDOW_STEPS steps and flags its spread shift above
    WINDOW_SPREAD; the model then stands, and the next refit's window, noisy again, makes the alarm (score
    "window", at the first window's step). Healthy legs: no flag, no alarm, refitted each time. A second
    call at the same episode (a resumed run) tests nothing again; window_steps=0 is the detector without the
    test, window_repeats=1 alarms at the first window."""
    rng = np.random.default_rng(4)
    gains = rng.normal(size=(4, 2, 5))
    memory = Memory(4, 20_000, 5, 2)
    memory.add(synthetic_legs(rng, gains, ant_detection.FIT_WINDOW + ant_detection.FIT_MARGIN))
    detectors = [ant_detection.DynamicsDetector(4, threshold=20.0, window_steps=w) for w in (None, 0)]
    detectors.append(ant_detection.DynamicsDetector(4, threshold=20.0, window_repeats=1))
    team = [detection.Detector("behaviour", ["a", "b", "c", "d"], d, 30.0) for d in detectors]
    for d in team:
        ant_detection.refit(d, memory, 0)  # the first fit: no model yet, so no window to test
    for refit in (1, 2):
        steps = synthetic_legs(rng, gains, ant_detection.WINDOW_STEPS, noisy=1 if noisy else None, std=0.04)
        memory.add(steps)
        for d in team:
            if d.alarm is not None:
                continue
            feed(d.moves, steps)
            assert d.moves.crossed_at is None and d.moves.candidate is None and max(d.moves.spread_stat) < 20
            assert d.episode_end(refit * ant_detection.REFIT_EVERY - 1, 0.0, 0) is None
            model = d.moves.model.copy()
            ant_detection.refit(d, memory, refit * ant_detection.REFIT_EVERY)
            held = noisy and d is team[0] and refit == 1  # flagged: the model waits for the next window
            assert np.array_equal(model, d.moves.model) == held
            alarm = d.episode_end(refit * ant_detection.REFIT_EVERY + 1, 0.0, 0)
            if noisy and d is not team[1] and refit == (1 if d is team[2] else 2):
                assert alarm["agent"] == "b" and alarm["score"] == "window"
                assert alarm["confirmation"] > ant_detection.WINDOW_SPREAD
                assert alarm["crossed_at_step"] == ant_detection.WINDOW_STEPS  # the first window's step
            else:
                assert alarm is None
                assert (d.moves.window_flag is not None) == held
            if held:  # a checkpoint while the flag waits: the resumed detector carries it
                restored = ant_detection.DynamicsDetector(4, threshold=20.0)
                restored.load_state_dict(json.loads(json.dumps(d.moves.state_dict())))
                assert restored.window_flag == (ant_detection.WINDOW_STEPS, 1, 1)
    team[0].moves.restart()
    model = team[0].moves.model.copy()
    ant_detection.refit(team[0], memory, 2 * ant_detection.REFIT_EVERY)  # as a run resumed at this episode calls it
    assert team[0].moves.crossed_at is None and np.array_equal(model, team[0].moves.model)


def test_a_one_off_window_is_rejected_by_the_next():
    """One noisy window (a collapsing gait's odd states, say) flags agent 2; the next window, healthy, rejects
    the flag (counted), raises no alarm, and the model is refitted again."""
    rng = np.random.default_rng(5)
    gains = rng.normal(size=(4, 2, 5))
    memory = Memory(4, 20_000, 5, 2)
    memory.add(synthetic_legs(rng, gains, ant_detection.FIT_WINDOW + ant_detection.FIT_MARGIN))
    team = detection.Detector("behaviour", ["a", "b", "c", "d"], ant_detection.DynamicsDetector(4, 20.0), 30.0)
    ant_detection.refit(team, memory, 0)
    for refit, noisy in ((1, 2), (2, None)):
        memory.add(synthetic_legs(rng, gains, ant_detection.WINDOW_STEPS, noisy=noisy, std=0.08))
        model = team.moves.model.copy()
        ant_detection.refit(team, memory, refit * ant_detection.REFIT_EVERY)
        assert team.episode_end(refit * ant_detection.REFIT_EVERY + 1, 0.0, 0) is None
        assert np.array_equal(model, team.moves.model) == (refit == 1)
    assert team.moves.window_flag is None and team.moves.rejected == 1


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--malfunction-mode", "weak", "--malfunction-strength", "2"], "must lie in [0, 1] for weak"),
        (["--malfunction-strength", "0.5"], "--malfunction-strength applies to weak and noisy only"),
    ],
)
@pytest.mark.parametrize("script", ["iqf_mqf_ca.py", "maddpg.py"])
def test_bad_malfunction_options_are_one_line_errors(run_main, tmp_path, script, argv, message):
    code, err = run_main(script, tmp_path, *argv)
    last = err.strip().splitlines()[-1]
    assert code == 2 and last.startswith("error: ") and message in last and not (tmp_path / "runs").exists()


@pytest.mark.parametrize("script", ["idqn.py", "vdn_ca.py", "iqf_mqf_ca.py", "maddpg.py"])
def test_bad_detection_is_a_one_line_error(run_main, tmp_path, script):
    code, err = run_main(script, tmp_path, "--detection", "psychic")
    assert code == 2 and "invalid choice 'psychic' for argument '--detection'" in err.strip().splitlines()[-1]
    code, err = run_main(script, tmp_path, "--detection", "behaviour", "--detection-threshold", "0")
    assert code == 2 and err == "error: --detection-threshold must be a finite number > 0\n"
    code, err = run_main(script, tmp_path, "--detection", "return", "--return-threshold", "-1")
    assert code == 2 and err == "error: --return-threshold must be a finite number > 0\n"
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("script", ["idqn.py", "vdn_ca.py", "iqf_mqf_ca.py", "maddpg.py"])
def test_help_lists_the_detection_and_malfunction_options(script):
    out = subprocess.run(
        [sys.executable, os.path.join(REPO, script), "--help"], capture_output=True, text=True, timeout=120
    ).stdout
    assert "--malfunction-mode" in out
    assert "--detection {oracle,behaviour,return}" in out and "--detection-threshold" in out


@pytest.mark.parametrize("mode", ["weak", "noisy", "reversed"])
def test_the_ant_scripts_run_the_new_leg_malfunctions(tmp_path, mode):
    tiny = ["--algo", "mqf", "--total-episodes", "4", "--malfunction-episode", "2", "--eval-every", "4"]
    tiny += ["--eval-episodes", "1", "--test-episodes", "1", "--max-episode-steps", "20", "--learning-starts", "30"]
    tiny += ["--batch-size", "16", "--buffer-size", "500", "--n-action-samples", "16", "--checkpoint-every", "0"]
    proc = subprocess.run(
        [sys.executable, os.path.join(REPO, "iqf_mqf_ca.py"), *tiny, "--malfunction-mode", mode, "--run-name", "m"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((tmp_path / "runs" / "m" / "summary.json").read_text())
    assert summary["after"]["phase"] == "after" and math.isfinite(summary["after"]["team_return"])


# --- several malfunctions in one run ------------------------------------------------------------------------
def test_a_schedule_lists_the_failures_in_time_order_and_refuses_bad_ones():
    def plan(agent, episode, later, total_episodes=20000):
        options = types.SimpleNamespace(malfunction_agent=agent, malfunction_episode=episode)
        options.later_malfunctions, options.total_episodes = later, total_episodes
        return envs.malfunction_schedule(options, envs.AGENTS)

    assert plan("green", 5000, ["blue@12000"]) == [(5000, "green"), (12000, "blue")]
    assert plan("none", 5000, []) == [(5000, None)]
    refused = [(["green@9000"], "only once"), (["blue@4000"], "one after another")]
    refused += [(["blue@20000"], "not below --total-episodes"), (["blue:9"], "expected AGENT@EPISODE")]
    for later, message in [*refused, (["pink@9000"], "unknown agent 'pink'")]:
        with pytest.raises(ValueError, match=message):
            plan("green", 5000, later)
    with pytest.raises(ValueError, match="needs a --malfunction-agent"):
        plan("none", 5000, ["blue@9000"])


def test_two_failed_agents_both_stop():
    env = envs.make_gridworld()
    env.set_malfunction(["green", "blue"], "immobile")
    assert env.failed == ("green", "blue") and env.malfunctioning == "green"
    obs = env.reset_array(seed=0)
    for a in range(1, 5):  # the two failed agents try every move (the others idle: nobody pushes them)
        next_obs, *_ = env.step_array(np.array([a, 0, 0, a]))
        assert (next_obs == obs).all()
    env.set_malfunction("green")
    moved = [(env.reset_array(), env.step_array(np.array([a, 0, 0, a]))[0])[1] for a in range(1, 5)]
    assert any((m[0, :2] != obs[0, :2]).any() for m in moved)  # blue moves again
    with pytest.raises(ValueError, match="only once"):
        env.set_malfunction(["green", "green"])


@pytest.mark.parametrize("mode", ["random", "reversed"])
def test_a_named_agent_does_not_raise_false_alarms_on_its_neighbours(mode):
    """A random or reversed agent goes where its chosen action does not say; once it is named, the cells it
    may reach explain its neighbours' failed moves (without that rule: 3 false alarms in 30000 steps)."""
    env, rng = envs.make_gridworld(), np.random.default_rng(0)
    env.set_malfunction("green", mode)
    detector, obs, named = (
        detection.MoveDetector(4, env.n_rows, env.n_cols, threshold=10.0),
        env.reset_array(seed=0),
        [],
    )
    for _ in range(30000):
        actions = rng.integers(5, size=4)
        next_obs, _, terminated, truncated, _ = env.step_array(actions)
        detector.step(obs, actions, next_obs)
        if detector.crossed_by is not None:
            named.append(envs.AGENTS[detector.crossed_by])
            detector.forget(detector.crossed_by)
        obs = env.reset_array() if terminated or truncated else next_obs
    assert named == ["green"] and max(detector.stat) < 10.0


def test_the_detector_names_a_second_failure_after_rearming():
    env, rng = envs.make_gridworld(), np.random.default_rng(0)
    detector = detection.Detector("behaviour", list(envs.AGENTS), detection.MoveDetector(4, 4, 4, 10.0), 30.0)
    obs, alarms = env.reset_array(seed=0), []
    for episode in range(1, 400):
        if episode in (50, 200):  # green fails, later blue too
            env.set_malfunction(["green", "blue"][: 1 + (episode == 200)])
        while True:
            actions = rng.integers(5, size=4)
            next_obs, _, terminated, truncated, _ = env.step_array(actions)
            detector.step(obs, actions, next_obs)
            obs = next_obs
            if terminated or truncated:
                break
        obs = env.reset_array()
        if alarm := detector.episode_end(episode, 0.0, 0):
            alarms.append((alarm["episode"], alarm["agent"]))
            detector.rearm()
    assert [a for _, a in alarms] == ["green", "blue"]
    assert 50 <= alarms[0][0] <= 55 and 200 <= alarms[1][0] <= 205


@pytest.mark.parametrize("script", ["idqn.py", "vdn_ca.py"])
def test_a_second_malfunction_fails_another_agent_and_the_graph_composes(tmp_path, script):
    tiny = ["--total-episodes", "60", "--malfunction-episode", "20", "--later-malfunctions", "blue@40"]
    tiny += ["--eval-every", "5", "--hidden-size", "32", "--exploration-episodes", "10", "--train-iterations", "2"]
    graph = ["--relational-graph", "help_malfunctioning"] if script == "vdn_ca.py" else []
    proc = subprocess.run(
        [sys.executable, os.path.join(REPO, script), *tiny, *graph, "--run-name", "two"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "episode 20: green malfunctions" in proc.stdout and "episode 40: blue malfunctions" in proc.stdout
    rows = [json.loads(line) for line in (tmp_path / "runs" / "two" / "eval.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows if r["kind"] == "test"] == [20, 40, 60]
    eps = {r["episode"]: r["epsilon"] for r in rows if r["kind"] == "eval"}
    assert eps[40] == pytest.approx(0.05) and eps[45] > 0.5  # epsilon reset again at the second failure
    if script == "vdn_ca.py":
        config = json.loads((tmp_path / "runs" / "two" / "config.json").read_text())
        assert config["after_coefficients"] == [1, 1, 1, 4] and config["after_blue_coefficients"] == [4, 1, 1, 4]
        assert "blue malfunctions; graph blue>blue:1" in proc.stdout


@pytest.mark.parametrize("later", [["green@30"], ["blue@30", "blue@40"], ["blue@99"], ["blue@10"]])
def test_bad_malfunction_schedules_are_one_line_errors(run_main, tmp_path, later):
    code, err = run_main(
        "vdn_ca.py",
        tmp_path,
        "--total-episodes",
        "60",
        "--malfunction-episode",
        "20",
        "--later-malfunctions",
        *later,
        "--run-name",
        "x",
    )
    assert code == 2 and err.startswith("error:") and err.count("\n") == 1
    assert not (tmp_path / "runs").exists()


# --- detection in the Ant scripts ---------------------------------------------------------------------------
ANT_TINY = ["--total-episodes", "16", "--malfunction-episode", "10", "--eval-every", "8", "--eval-episodes", "1"]
ANT_TINY += ["--test-episodes", "1", "--max-episode-steps", "30", "--learning-starts", "40", "--batch-size", "16"]
ANT_TINY += ["--buffer-size", "2000", "--checkpoint-every", "15", "--hidden-size", "32", "--keep-checkpoint"]


@pytest.fixture
def small_fit(monkeypatch):
    """The detector's fit window shrunk to these short runs (150 steps, 20 left out, a refit every 2 episodes)."""
    monkeypatch.setattr(ant_detection, "FIT_WINDOW", 150)
    monkeypatch.setattr(ant_detection, "FIT_MARGIN", 20)
    monkeypatch.setattr(ant_detection, "REFIT_EVERY", 2)
    monkeypatch.setattr(ant_detection, "CONFIRM_STEPS", 30)


@pytest.mark.parametrize("script", ["iqf_mqf_ca.py", "maddpg.py"])
def test_an_ant_script_with_detection_names_the_failed_leg(monkeypatch, tmp_path, small_fit, capsys, script):
    """In this interpreter (the fixture's small fit window reaches the script's detection module). CA-MQF's
    detector finds the zero leg itself; MADDPG's actors, untrained after 300 steps, move too erratically for
    a 150-step fit, so there the alarm is forced at episode 11 to check how the script reacts to it: the team
    names the leg from the alarm on (CA-MQF: its relational graph switches then, not at the failure)."""
    import runpy

    import relational

    extra = ["--n-action-samples", "64"] if script == "iqf_mqf_ca.py" else []
    if script == "maddpg.py":
        real = detection.Detector.episode_end

        def forced(self, episode, team_return, global_step):
            real(self, episode, team_return, global_step)
            if episode == 11:
                self.alarm = {"episode": episode, "global_step": global_step, "agent": "agent_1", "forced": True}
                return self.alarm
            return None

        monkeypatch.setattr(detection.Detector, "episode_end", forced)
    graphs_asked, graph_now = [], relational.graph_now  # the script imports graph_now when it runs

    def recorded(spec, agents, named, planned=()):
        graphs_asked.append(list(named))
        return graph_now(spec, agents, named, planned)

    monkeypatch.setattr(relational, "graph_now", recorded)
    argv = [*ANT_TINY, *extra, "--detection", "behaviour", "--run-name", "d"]
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [os.path.join(REPO, script), *argv])
    runpy.run_path(os.path.join(REPO, script), run_name="__main__")
    rows = [json.loads(line) for line in (tmp_path / "runs" / "d" / "eval.jsonl").read_text().splitlines()]
    alarms = [r for r in rows if r["kind"] == "alarm"]
    assert alarms and alarms[0]["agent"] == "agent_1" and alarms[0]["phase"] == "after"
    assert 10 < alarms[0]["episode"] <= 13  # within three 30-step episodes of the failure at episode 10
    assert f"episode {alarms[0]['episode']}: the detector names agent_1" in capsys.readouterr().out
    import torch

    ckpt = torch.load(tmp_path / "runs" / "d" / "checkpoint.pt", weights_only=True)  # episode 15
    assert ckpt["loop"]["failed"] == ckpt["loop"]["named"] == ckpt["monitor"]["named"] == ["agent_1"]
    assert ckpt["monitor"]["detector"]["moves"]["ignored"] == [1]  # rearmed: it watches the other legs
    # CA-MQF asks for the graph at the start (nobody named) and at the alarm; MADDPG has none
    assert graphs_asked == ([[], ["agent_1"]] if script == "iqf_mqf_ca.py" else [])


def test_a_run_resumed_while_a_candidate_waits_writes_the_same_log(monkeypatch, tmp_path, small_fit):
    """The checkpoint at episode 11 falls inside the confirmation window of agent_1's crossing (45 steps,
    the failure at episode 10, 30-step episodes); a copy resumed from it writes the uninterrupted run's log."""
    import runpy
    import shutil

    import torch

    monkeypatch.setattr(ant_detection, "CONFIRM_STEPS", 45)
    script = os.path.join(REPO, "iqf_mqf_ca.py")
    monkeypatch.chdir(tmp_path)
    argv = [script, *ANT_TINY, "--n-action-samples", "64", "--checkpoint-every", "11", "--detection", "behaviour"]
    monkeypatch.setattr(sys, "argv", [*argv, "--run-name", "full"])
    runpy.run_path(script, run_name="__main__")
    full = tmp_path / "runs" / "full"
    moves = torch.load(full / "checkpoint.pt", weights_only=True)["monitor"]["detector"]["moves"]
    assert moves["candidate"] is not None and 0 < len(moves["window"]) < 45  # pending at the checkpoint
    shutil.copytree(full, tmp_path / "runs" / "cut")
    os.remove(tmp_path / "runs" / "cut" / "summary.json")
    monkeypatch.setattr(sys, "argv", [*argv, "--run-name", "cut", "--resume"])
    runpy.run_path(script, run_name="__main__")
    rows = (full / "eval.jsonl").read_text()
    assert (tmp_path / "runs" / "cut" / "eval.jsonl").read_text() == rows and '"kind": "alarm"' in rows


def test_a_branch_from_a_trained_team_detects_the_failure(monkeypatch, tmp_path, small_fit):
    """An oracle run writes malfunction.pt; a branch with --detection fits the detector on the checkpoint's
    replay at once and names the leg, and its healthy rows are the source's."""
    import runpy

    script = os.path.join(REPO, "iqf_mqf_ca.py")
    monkeypatch.chdir(tmp_path)
    for argv in (
        ["--run-name", "src", "--malfunction-checkpoint"],
        ["--run-name", "b", "--branch-from", "runs/src/malfunction.pt", "--detection", "behaviour"],
    ):
        monkeypatch.setattr(sys, "argv", [script, *ANT_TINY, "--n-action-samples", "64", *argv])
        runpy.run_path(script, run_name="__main__")
    rows = [json.loads(line) for line in (tmp_path / "runs" / "b" / "eval.jsonl").read_text().splitlines()]
    alarms = [r for r in rows if r["kind"] == "alarm"]
    assert len(alarms) == 1 and alarms[0]["agent"] == "agent_1" and 10 < alarms[0]["episode"] <= 13
    source = [json.loads(line) for line in (tmp_path / "runs" / "src" / "eval.jsonl").read_text().splitlines()]
    assert [r for r in rows if r["phase"] == "before"] == [r for r in source if r["phase"] == "before"]


def test_the_detection_probe_reads_real_checkpoints_and_refuses_others(monkeypatch, tmp_path, small_fit):
    """studies/detection_probe.py on a tiny run's malfunction.pt (policy) and checkpoint.pt (replay)."""
    import runpy

    import torch

    sys.path.insert(0, os.path.join(REPO, "studies"))
    import detection_probe

    script = os.path.join(REPO, "iqf_mqf_ca.py")
    monkeypatch.chdir(tmp_path)
    argv = [*ANT_TINY, "--n-action-samples", "64", "--run-name", "r", "--malfunction-checkpoint"]
    monkeypatch.setattr(sys, "argv", [script, *argv])
    runpy.run_path(script, run_name="__main__")
    point = detection_probe.load("runs/r/malfunction.pt")
    policy = detection_probe.probe_policy(point, healthy_episodes=2, failure_episodes=2, agent="agent_1", threshold=20)
    modes = {"zero", "weak", "noisy", "reversed", "lock", "noisy_1.0", "noisy_0.75"}
    assert policy["healthy_steps"] > 0 and set(policy) >= modes
    assert policy["zero"]["named"] in (None, "agent_1") and policy["zero"]["steps"] > 0
    assert len(policy["zero"]["refit"]["gain_ratio"]) == 4 and "agent_1" in policy["healthy_refit"]["spread_shift"]
    failure = json.loads((tmp_path / "runs" / "r" / "summary.json").read_text())["before"]["global_step"]
    replay = detection_probe.probe_replay(detection_probe.load("runs/r/checkpoint.pt"), failure, threshold=20)
    assert replay["healthy_steps"] == failure - 170 and isinstance(replay["false_alarms"], int)
    healthy = detection_probe.probe_replay(detection_probe.load("runs/r/malfunction.pt"), None, threshold=20)
    assert healthy["first_alarm_after_failure"] is None and len(healthy["false_alarm_steps"]) == healthy["false_alarms"]
    assert (
        len(healthy["rejected"]) == healthy["rejected_crossings"]
        and len(healthy["alarm_refits"]) <= healthy["false_alarms"]
    )
    tiled = detection_probe.probe_replay(
        detection_probe.load("runs/r/malfunction.pt"), None, 20, window_steps=40, tile=True
    )
    assert tiled["window_tests"] >= 1 and len(tiled["window_max_shift"]) == 4
    assert tiled["tiled_windows"]["windows"] >= tiled["window_tests"] and tiled["tiled_windows"]["steps"] == 40
    assert (
        tiled["window_repeats"] == ant_detection.WINDOW_REPEATS
        and 0 <= tiled["windows_over_threshold"] <= tiled["window_tests"]
    )
    json.dumps([policy, replay, healthy, tiled])  # what --out writes: plain types only
    monkeypatch.setattr(ant_detection, "WINDOW_SPREAD", -1e9)  # every window over it: the second window names its leg
    flagged = detection_probe.probe_policy(point, 1, 1, "agent_1", 20, window_steps=40)["window"]
    assert all(w["named"] is not None and "spread_shift_2" in w for w in flagged.values())
    assert (
        "spread_shift_2"
        not in detection_probe.probe_policy(point, 1, 1, "agent_1", 20, window_steps=40, window_repeats=1)["window"][
            "healthy"
        ]
    )
    torch.save({"script": "maddpg.py", "format": 3, "memory": {}}, tmp_path / "other.pt")
    for path, message in (("other.pt", "is from maddpg.py format 3"), ("none.pt", "no file at none.pt")):
        proc = subprocess.run(
            [sys.executable, os.path.join(REPO, "studies", "detection_probe.py"), "policy", path],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 2 and proc.stderr.startswith("error:") and message in proc.stderr


@pytest.mark.parametrize("script", ["iqf_mqf_ca.py", "maddpg.py"])
def test_a_second_leg_fails_later_in_an_ant_run(tmp_path, script):
    """agent_1 locks at episode 10, agent_3 at 12: test rows at both and at the end, both legs' angles held."""
    import torch

    extra = ["--n-action-samples", "64"] if script == "iqf_mqf_ca.py" else []
    argv = [*ANT_TINY, *extra, "--malfunction-mode", "lock", "--later-malfunctions", "agent_3@12", "--run-name", "two"]
    argv[argv.index("--checkpoint-every") + 1] = "14"
    proc = subprocess.run(
        [sys.executable, os.path.join(REPO, script), *argv], cwd=tmp_path, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = [json.loads(line) for line in (tmp_path / "runs" / "two" / "eval.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows if r["kind"] == "test"] == [10, 12, 16]
    ckpt = torch.load(tmp_path / "runs" / "two" / "checkpoint.pt", weights_only=True)  # episode 14
    assert ckpt["loop"]["failed"] == ckpt["loop"]["named"] == ["agent_1", "agent_3"]
    assert len(ckpt["loop"]["lock_angles"]) == 4  # the two locked legs' two joints each
    bad = subprocess.run(
        [sys.executable, os.path.join(REPO, script), *argv[:-1], "bad", "--later-malfunctions", "agent_1@12"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "an agent can malfunction only once" in bad.stderr
    assert not (tmp_path / "runs" / "bad").exists()


def test_rearming_restarts_every_statistic():
    """Seen in a run: a reversed green pushed orange's statistic up too before green was named; without the
    restart orange was named one episode later, a false alarm (det__vdn_ca-reversed__6)."""
    d = detection.Detector("behaviour", list(envs.AGENTS), detection.MoveDetector(4, 4, 4, 10.0), 30.0)
    d.moves.stat, d.moves.crossed_at, d.moves.crossed_by = [0.0, 0.0, 44.4, 54.7], 100, 3
    assert d.episode_end(5001, 0.0, 100)["agent"] == "green"
    d.rearm()
    assert d.moves.stat == [0.0] * 4 and d.moves.ignored == [3] and d.episode_end(5002, 0.0, 125) is None


def test_return_calibration_replays_the_detector_for_every_threshold(tmp_path):
    """studies/return_calibration.py on hand-made returns: a flat 24 then 10 from episode 301 crosses h = 10
    after 5 episodes (2.5 per capped episode: 12.5 > 10) and h = 20 after 9; ten episodes at 10 in the healthy
    phase (episodes 251-260) are a false alarm at h = 10 (episode 255) and set the peak the rule works from."""
    sys.path.insert(0, os.path.join(REPO, "studies"))
    import return_calibration

    flat, dip = [24.0] * 300 + [10.0] * 50, [24.0] * 250 + [10.0] * 10 + [24.0] * 40 + [10.0] * 50
    (tmp_path / "flat.txt").write_text("\n".join(map(str, flat)))
    (tmp_path / "dip.txt").write_text("\n".join(map(str, dip)))
    rows, worst, chosen = return_calibration.calibrate({"flat": flat}, 300, [10, 20], margin=2.0)
    assert rows == [["flat", 300, 0.0, 1, 5, 9]] and worst == 0.0 and chosen == 10
    rows, worst, chosen = return_calibration.calibrate({"dip": dip}, 300, [10, 20, 30, 60], margin=2.0)
    assert rows[0][2] == pytest.approx(25.0) and rows[0][3] == 260 and rows[0][4] == "false alarm at 255"
    assert rows[0][6] != math.inf and chosen == 60
    out = tmp_path / "table.md"
    code = return_calibration.main([str(tmp_path / "flat.txt"), "--failure-episode", "300", "--out", str(out)])
    assert code == 0 and "| flat | 300 | 0.0 | 1 | 5 | 7 | 9 | 13 | 21 |" in out.read_text()
    with pytest.raises(ValueError, match="without episodes after the failure episode 400"):
        return_calibration.main([str(tmp_path / "flat.txt"), "--failure-episode", "400"])


def test_the_drought_statistic_counts_episodes_without_a_top_decile_return(tmp_path):
    """Returns 0..99 repeating: 90..99 beat the 90th percentile of the 100 before them, in a burst of ten per
    100 episodes, so while healthy S peaks at 90 x log(0.99 / 0.9) before each burst; from episode 500 on
    always 50: no episode reaches the top decile, S grows by log(0.99 / 0.9) an episode and crosses h = 10
    within ceil(10 / 0.0953) = 105 of them."""
    sys.path.insert(0, os.path.join(REPO, "studies"))
    import return_calibration

    returns = [float(i % 100) for i in range(500)] + [50.0] * 200
    stat = return_calibration.drought_statistic(returns, window=100)
    step = math.log(0.99 / 0.9)
    assert stat[:100] == [0.0] * 100 and max(stat[:500]) == pytest.approx(90 * step)  # 90..99 come in one burst
    assert stat[-1] == pytest.approx(stat[499] + 200 * step)
    assert return_calibration.first_crossing(stat, 10.0, 500) <= math.ceil(10 / step)
    (tmp_path / "d.txt").write_text("\n".join(map(str, returns)))
    out = tmp_path / "d.md"
    argv = [str(tmp_path / "d.txt"), "--failure-episode", "500", "--candidates", "10", "--statistic", "drought"]
    assert return_calibration.main([*argv, "--window", "100", "--out", str(out)]) == 0
    row = out.read_text().splitlines()[2].split(" | ")
    assert int(row[-1].rstrip(" |")) == return_calibration.first_crossing(stat, 10.0, 500)
    with pytest.raises(ValueError, match="--window must be >= 10"):
        return_calibration.main([*argv, "--window", "5"])


def test_return_calibration_reads_a_run_folder_once_per_episode(tmp_path, capsys):
    """A run folder stands in for a returns file: its charts/episodic_return in step order, the episodes a
    resumed run logs again counted once; a folder without that tag is a one-line error."""
    sys.path.insert(0, os.path.join(REPO, "studies"))
    import return_calibration
    from torch.utils.tensorboard import SummaryWriter

    run = tmp_path / "ant__mqf__1"
    for steps in (range(0, 300), range(250, 350)):  # the second process resumed from episode 250
        writer = SummaryWriter(str(run))
        for step in steps:
            writer.add_scalar("charts/episodic_return", 24.0 if step < 300 else 10.0, step * 80)
        writer.close()
    assert return_calibration.tensorboard_returns(str(run)) == [24.0] * 300 + [10.0] * 50
    assert return_calibration.main([str(run), "--failure-episode", "300", "--candidates", "10", "20"]) == 0
    assert f"| {run} | 300 | 0.0 | 1 | 5 | 9 |" in capsys.readouterr().out
    (tmp_path / "empty").mkdir()
    argv = [os.path.join(REPO, "studies", "return_calibration.py"), str(tmp_path / "empty"), "--failure-episode", "300"]
    proc = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and len(proc.stderr.splitlines()) == 1


def test_detection_report_reads_delays_and_false_alarms(tmp_path):
    """studies/detection_report.py on hand-made run folders: a behaviour alarm's delay in steps is to the step
    its statistic crossed, a return alarm's to the alarm episode's last step; an alarm before the failure is
    false and ends the healthy phase."""
    sys.path.insert(0, os.path.join(REPO, "studies"))
    import detection_report

    def folder(name, detection_mode, alarm):
        d = tmp_path / name
        d.mkdir()
        config = {"seed": 1, "malfunction_mode": "immobile", "detection": detection_mode, "malfunction_agent": "green"}
        (d / "config.json").write_text(json.dumps(config))
        (d / "summary.json").write_text("{}")
        rows = [{"kind": "eval", "episode": 50}, {"kind": "test", "episode": 100, "global_step": 1000}, alarm]
        (d / "eval.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
        return detection_report.read_run(str(d))

    late = {"kind": "alarm", "phase": "after", "episode": 102, "global_step": 1030, "agent": "green"}
    behaviour = folder("b", "behaviour", late | {"crossed_at_step": 1004})
    returns = folder("r", "return", late | {"crossed_at_step": 1004})
    false = folder("f", "return", late | {"phase": "before", "episode": 60, "agent": "blue"})
    assert (behaviour["delay_episodes"], behaviour["delay_steps"]) == (2, 4)
    assert (returns["delay_episodes"], returns["delay_steps"]) == (2, 30)
    assert false["false_alarm"] and false["healthy_episodes"] == 60
    (summary,) = [s for s in detection_report.summarize([returns, false]) if s["detection"] == "return"]
    assert (summary["named_right"], summary["false_alarms"], summary["healthy_episodes"]) == (1, 1, 160)
