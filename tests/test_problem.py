"""tuning.problem: a Problem equal field by field to an earlier one is that one, with what
it compiled; any difference in a field that changes the computation makes a new one."""
from __future__ import annotations

import dataclasses

import numpy as np

import hydrojax as hj
from tuning import objective as ob
from tuning import problem as pr
from tuning.space import make_space


def _make(cfg=None, keys=None, n_startup=100, block=25, checkpoint=True, grad_mode="reverse"):
    cfg = cfg or hj.default_config().with_sim(duration=0.05)
    space = make_space(cfg, "C1", keys=keys)
    spec = ob.ObjectiveSpec(n_steps=cfg.n_steps, n_startup=n_startup)
    return pr.make_problem(cfg, "C1", space, spec, block=block, checkpoint=checkpoint, grad_mode=grad_mode)


def test_an_equal_problem_is_the_earlier_one_with_its_compiled_functions():
    a = _make()
    fwd = a.forward_fn()  # nothing is compiled until called: this test compiles nothing
    b = _make()  # built again from scratch: new Config, GainSpace and spec objects
    assert b is a and b.forward_fn() is fwd and b.records_fn(5) is a.records_fn(5)
    assert a.records_fn(5) is not a.records_fn(10)
    base = hj.default_config().with_sim(duration=0.05)
    others = [_make(keys=["k1", "k2"]), _make(n_startup=101), _make(block=50), _make(checkpoint=False),
              _make(grad_mode="forward"),
              _make(cfg=base.with_sim(duration=0.06)),
              _make(cfg=base.with_values({"plant": {"JL": 12.0}})),  # a constant, not only the shapes
              _make(cfg=base.with_values({"gains": {"k1": [30.0, 30.0]}}))]
    for o in others:
        assert o is not a and o.forward_fn() is not fwd
    assert len({id(o) for o in others}) == len(others)
    # a box that differs in one bound is another problem (the projection bakes it in)
    s = a.space
    lo = dict(s.lo, k1=np.asarray(s.lo["k1"]) * 0.5)
    c = pr.make_problem(a.cfg, "C1", dataclasses.replace(s, lo=lo), a.spec, block=a.block)
    assert c is not a


def test_only_the_last_eight_are_kept():
    first = _make(n_startup=10)
    for k in range(pr._MADE_MAX):
        _make(n_startup=11 + k)
    again = _make(n_startup=10)
    assert again is not first and again.spec == first.spec
    assert len(pr._MADE) <= pr._MADE_MAX
