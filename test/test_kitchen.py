"""Franka Kitchen: the environment by our task names and the scripted microwave expert."""

from __future__ import annotations

import pytest

from p2r_ros.sim.kitchen import KITCHEN_TASKS, make_expert, make_kitchen_env, run_expert


@pytest.mark.parametrize('task', ['microwave', 'slide-cabinet'])
def test_the_experts_complete_their_task_on_fixed_seeds(task):
    for seed in (0, 7):
        done, steps = run_expert(task, seed)
        assert done and steps < 250, (seed, steps)


def test_unknown_tasks_and_tasks_without_an_expert_are_refused_by_name():
    with pytest.raises(ValueError, match="unknown Franka Kitchen task 'oven'; choose from microwave"):
        make_kitchen_env('oven')
    assert set(KITCHEN_TASKS) >= {'microwave', 'kettle', 'slide-cabinet'}
    with pytest.raises(ValueError, match="no scripted expert for the kitchen task 'kettle' yet; there is one for: "
                                         'microwave, slide-cabinet'):
        make_expert('kettle', None)
