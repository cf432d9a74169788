"""The epoch plan is uniform without replacement, resumable, and the same batches reach any number of workers."""
import numpy as np
import pytest

from stages.training.stream import EpochSampler, PlannedBatches, TrainingBatches, TrainingShape
from tests.stages.ops.test_patches import _shape


def test_an_epoch_draws_without_replacement_from_all_shapes():
    sampler = EpochSampler(sizes=[30, 50, 20], draws=[1, 2, 1], samples=80, batch_size=16, seed=0)
    batches = sampler.epoch()
    assert [len(b[0]) for b in batches] == [16] * 5
    flat = np.concatenate([sampler.offsets[s] + r for s, r, _ in batches])
    assert len(np.unique(flat)) == 80 and flat.max() < 100
    assert all(((d >= 0) & (d < np.array([1, 2, 1])[s])).all() for s, _, d in batches)


def test_inclusion_is_uniform_over_epochs():
    sampler = EpochSampler(sizes=[10, 30], draws=[1, 1], samples=8, batch_size=8, seed=1)
    counts = np.zeros(40)
    for _ in range(2000):
        s, r, _ = sampler.epoch()[0]
        counts[sampler.offsets[s] + r] += 1
    from scipy.stats import chisquare

    assert chisquare(counts).pvalue > 1e-3  # each of the 40 rows is picked with probability 8/40


def test_sampler_state_resumes_the_same_stream():
    a = EpochSampler(sizes=[40], draws=[3], samples=30, batch_size=7, seed=5)
    a.epoch()
    state = a.state()
    expected = a.epoch()
    b = EpochSampler(sizes=[40], draws=[3], samples=30, batch_size=7, seed=99)
    b.set_state(state)
    assert all(all(np.array_equal(x, y) for x, y in zip(p, q)) for p, q in zip(b.epoch(), expected))


def test_a_mixed_batch_keeps_plan_order_and_weights():
    shapes = [TrainingShape(_shape(seed=i), np.full(30, 0.5 + i, np.float32)) for i in range(2)]
    shape, row, draw = np.array([1, 0, 1, 0]), np.array([3, 4, 5, 6]), np.array([0, 1, 1, 0])
    batch = TrainingBatches(shapes, m=4)(shape, row, draw)
    from stages.ops.patches import assemble

    for b in range(4):
        single = assemble(shapes[shape[b]].arrays, row[b:b + 1], draw[b:b + 1], 4)
        for name in single._fields:
            assert batch[name][b].numpy().tobytes() == getattr(single, name)[0].tobytes(), name
    assert batch["weight"].tolist() == [1.5, 0.5, 1.5, 0.5]


def test_a_row_beyond_its_own_shape_is_refused():
    shapes = [TrainingShape(_shape(q=30, seed=0), np.ones(30, np.float32)),
              TrainingShape(_shape(q=10, seed=1), np.ones(10, np.float32))]
    with pytest.raises(ValueError, match=r"rows must be in \[0, Q=10\) of shape 1; got 12"):
        TrainingBatches(shapes, m=4)(np.array([0, 1]), np.array([12, 12]), np.array([0, 0]))


@pytest.mark.parametrize("workers", [0, 2])
def test_any_worker_count_yields_the_same_batches(workers):
    import torch

    shapes = [TrainingShape(_shape(seed=i), np.ones(30, np.float32)) for i in range(2)]
    plan = EpochSampler(sizes=[30, 30], draws=[2, 2], samples=40, batch_size=8, seed=3).epoch()
    batches = TrainingBatches(shapes, 4)
    loader = torch.utils.data.DataLoader(PlannedBatches(batches, plan), batch_size=None, num_workers=workers)
    reference = [batches(*p) for p in plan]
    got = list(loader)
    assert len(got) == len(reference)
    for g, r in zip(got, reference):
        assert torch.equal(g["patch"], r["patch"]) and torch.equal(g["weight"], r["weight"])


def test_a_last_batch_of_one_is_dropped():
    sampler = EpochSampler(sizes=[17], draws=[1], samples=17, batch_size=8, seed=0)
    assert [len(b[0]) for b in sampler.epoch()] == [8, 8]
