"""The training task without a browser: the adaptive procedures against simulated observers,
the simulated student through the real pipeline, a simulated cohort like the VHB study's."""

import math

import numpy as np
import pytest

from tchi_web.core import ParameterError
from tchi_web.haptics.scene import load_scene
from tchi_web.training import (
    CHANCE,
    CRITERION,
    TEST_DIFFERENCES,
    FixedSet,
    QuestPlus,
    SimulatedStudent,
    Staircase,
    TrainingSession,
    localisation_probability,
    posterior_estimate,
)
from tchi_web.training.student import correct_probability, noise_for_weber


@pytest.fixture(scope="module")
def scene(back_scene):
    """The shared back scene (conftest), under this module's name for it."""
    return back_scene


def run_observer(procedure, threshold, seed):
    rng = np.random.default_rng(seed)
    while not procedure.finished:
        d = procedure.next_difference
        procedure.update(d, bool(rng.random() < localisation_probability(d, threshold)))
    return procedure.estimate()


def test_the_psychometric_function_has_chance_and_criterion_where_stated():
    assert localisation_probability(0.2, 0.2) == pytest.approx(CRITERION)
    assert localisation_probability(1e-4, 0.2) == pytest.approx(CHANCE, abs=1e-3)
    assert localisation_probability(5.0, 0.2) == pytest.approx(0.98, abs=1e-3)  # 1 - lapse


@pytest.mark.parametrize("threshold", [0.07, 0.14, 0.28])
def test_the_staircase_recovers_a_known_threshold(threshold):
    estimates = [run_observer(Staircase(), threshold, seed) for seed in range(200)]
    median = np.median([e.weber for e in estimates])
    assert abs(median / threshold - 1) < 0.15, median
    assert all(e.low <= e.weber <= e.high for e in estimates)
    first = Staircase()
    assert first.next_difference == pytest.approx(0.6)  # it starts obvious


def test_the_staircase_goes_down_after_two_right_and_up_after_one_wrong():
    s = Staircase(first_step_log10=0.2)
    s.update(0.6, True)
    assert s.next_difference == pytest.approx(0.6)
    s.update(0.6, True)
    assert s.next_difference == pytest.approx(0.6 / 10**0.2)
    s.update(s.next_difference, False)
    assert s.next_difference == pytest.approx(0.6)
    assert len(s.reversals) == 1


def test_quest_plus_recovers_a_known_threshold():
    estimates = [run_observer(QuestPlus(max_trials=30), 0.14, seed) for seed in range(6)]
    median = np.median([e.weber for e in estimates])
    assert abs(median / 0.14 - 1) < 0.25, median
    assert all(e.low < 0.14 * 1.5 and e.high > 0.14 / 1.5 for e in estimates)


def test_the_fixed_test_set_and_its_posterior():
    fixed = FixedSet(seed=3)
    assert sorted(set(fixed.order)) == list(TEST_DIFFERENCES) and len(fixed.order) == 28
    assert fixed.order != FixedSet(seed=4).order
    estimates = [run_observer(FixedSet(seed=s), 0.2, s).weber for s in range(100)]
    assert abs(np.median(estimates) / 0.2 - 1) < 0.15
    assert posterior_estimate([]) is None


def test_the_decision_probability_matches_a_direct_monte_carlo():
    """`correct_probability` integrates what a brute-force simulation of the decision gives."""
    rng = np.random.default_rng(0)
    sigma, diff, n = noise_for_weber(0.2), 0.2, 200_000
    felt = sigma * rng.standard_normal((n, 12))
    felt[:, 0] += math.log1p(diff)  # the abnormal site is the left one of pair 0
    ratio = felt[:, 0::2] - felt[:, 1::2]
    correct = (np.argmax(np.abs(ratio), axis=1) == 0) & (ratio[:, 0] > 0)
    assert correct.mean() == pytest.approx(correct_probability(diff, sigma), abs=0.005)


def test_the_simulated_student_through_the_pipeline_is_right_as_often_as_its_model(scene):
    """Pressing through the real rendering gives the stiffness ratio the region has, so the
    student is right as often as the ideal model of the same student predicts."""
    student = SimulatedStudent(0.2, seed=5)
    session = TrainingSession(scene, student="sim", kind="demo", seed=5)
    rng = np.random.default_rng(5)
    right = 0
    n = 150
    for _ in range(n):
        session.next_trial(site=str(rng.choice(list(session.sites))), difference=0.2)
        answer = student.palpate_and_answer(session, 0.2)
        right += session.answer(answer, 10.0).correct
    assert right / n == pytest.approx(CRITERION, abs=0.11)  # 3 binomial SDs
    trial = session.results[-1]
    assert trial.path_m > 0.2 and trial.peak_force_n > 1.0  # 12 presses of 18 mm, 8 mm deep
    assert len(trial.touched) == 12  # every site was touched, within 15 mm


def test_a_practice_session_scores_and_a_test_gives_no_feedback(scene):
    student = SimulatedStudent(0.2, seed=1)
    practice = TrainingSession(scene, student="ann", kind="practice", seed=1)
    result = student.do_session(practice)
    assert 20 <= len(result.trials) <= 40
    assert result.weber_fraction is not None and result.weber_ci is not None
    low, high = result.weber_ci
    assert low <= result.weber_fraction <= high
    assert result.trials[0].difference == pytest.approx(0.6)  # starts obvious
    assert 0 < result.accuracy < 1 and result.mean_time_s > 0
    assert scene.regions == []  # the region is gone after the session
    test = TrainingSession(scene, student="ann", kind="test", seed=1)
    trial = test.next_trial()
    assert scene.regions[0].factor == pytest.approx(1 + trial.difference)
    assert scene.regions[0].centre == pytest.approx(test.sites[trial.site])
    feedback = test.answer(trial.site, 3.0)
    assert feedback.correct and not feedback.reveal and feedback.message == "Answer recorded."
    stopped = test.finish()  # stopped after one answer: scored, but no Weber fraction
    assert stopped.accuracy == 1.0 and stopped.weber_fraction is None and stopped.weber_ci is None


def test_bad_input_is_named(scene):
    with pytest.raises(ParameterError, match="kind"):
        TrainingSession(scene, student="a", kind="exam")
    with pytest.raises(ParameterError, match="student"):
        TrainingSession(scene, student="  ")
    demo = TrainingSession(scene, student="a", kind="demo")
    with pytest.raises(ParameterError, match="site must be one of"):
        demo.next_trial(site="T3 left", difference=0.2)
    with pytest.raises(ParameterError, match="difference"):
        demo.next_trial(site="T4 left", difference=3.0)
    demo.next_trial(site="T4 left", difference=0.3)
    with pytest.raises(ParameterError, match="answer the current trial"):
        demo.next_trial(site="T4 left", difference=0.3)
    with pytest.raises(ParameterError, match="site must be one of"):
        demo.answer("nowhere", 1.0)
    with pytest.raises(ParameterError, match="only a demo"):
        TrainingSession(scene, student="a").next_trial(site="T4 left")
    with pytest.raises(ParameterError, match="back"):
        TrainingSession(load_scene("wall.toml"), student="a")


@pytest.mark.slow
def test_a_simulated_cohort_reproduces_the_vhb_study(scene):
    """89 students, pre-test, six practice sessions, post-test; each student's Weber fraction
    starts from the study's pre-test distribution (28%, SD 9.5%) and halves with practice: the
    tests' estimates give the study's 28% and 14% (within 15%), and nearly everyone improves."""
    rng = np.random.default_rng(89)
    pre, post, practice_first, practice_last = [], [], [], []
    for k in range(89):
        w0 = float(np.clip(rng.normal(0.28, 0.095), 0.1, 0.6))
        student = SimulatedStudent(w0, w0 / 2, sessions=6, seed=k, perceive="ideal")
        results = []
        test = TrainingSession(scene, student=f"s{k}", kind="test", seed=k)
        results.append(student.do_session(test, weber=w0))
        for s in range(6):
            student.session_index = s
            session = TrainingSession(scene, student=f"s{k}", seed=100 * k + s)
            results.append(student.do_session(session))
        test = TrainingSession(scene, student=f"s{k}", kind="test", seed=k + 1000)
        results.append(student.do_session(test, weber=w0 / 2))
        pre.append(results[0].weber_fraction)
        post.append(results[-1].weber_fraction)
        practice_first.append(results[1].weber_fraction)
        practice_last.append(results[6].weber_fraction)
    pre, post = np.array(pre), np.array(post)
    assert abs(np.mean(pre) / 0.28 - 1) < 0.15, np.mean(pre)
    assert abs(np.mean(post) / 0.14 - 1) < 0.15, np.mean(post)
    assert np.mean(post < pre) > 0.9
    assert np.median(practice_last) < 0.7 * np.median(practice_first)
