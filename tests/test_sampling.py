from types import SimpleNamespace

import pytest
import torch

import gsff_plugin.build.select as sampling
from gsff_plugin.build.aggregate import aggregate_hits, parent_scores
from gsff_plugin.build.select import SelectSettings, first_free_best, knn_indices, sample_salient, select_map_gaussians
from gsff_plugin.build.split import split_gaussians
from gsff_plugin.config import BuildConfig
from gsff_plugin.errors import FrameMismatchError, InvalidConfigError
from gsff_plugin.gaussians import Gaussians


def clustered_points(num, seed=0):
    """Points in a few anisotropic clusters of very different density, far from the origin."""
    generator = torch.Generator().manual_seed(seed)
    centres = torch.randn(6, 3, generator=generator) * 30 + 500
    spread = torch.tensor([[5.0, 0.5, 0.05], [0.1, 0.1, 0.1], [2, 2, 2], [20, 1, 1], [0.01, 3, 0.5], [1, 1, 1]])
    which = torch.randint(0, 6, (num,), generator=generator)
    return centres[which] + torch.randn(num, 3, generator=generator) * spread[which]


def brute_force_knn(queries, points, k):
    return torch.cdist(queries.double(), points.double()).topk(min(k, len(points)), largest=False).indices


def sequential_first_free_best(groups, scores):
    """The rule as written: rows in order, each takes its best (then lowest-index) member not yet taken."""
    taken, chosen = set(), []
    for row in groups.tolist():
        free = [i for i in sorted(set(row), key=lambda i: (-float(scores[i]), i)) if i not in taken]
        chosen.append(free[0] if free else -1)
        taken.update(free[:1])
    return chosen


@pytest.mark.parametrize(("num", "num_queries", "k"), [(3000, 500, 32), (800, 900, 5), (20, 7, 32), (1, 3, 4)])
def test_knn_matches_brute_force(num, num_queries, k):
    points = clustered_points(num)
    generator = torch.Generator().manual_seed(1)
    # Half the queries are points of the set, half arbitrary positions (also outside the points' box).
    queries = torch.cat([points[torch.randint(0, num, (num_queries // 2,), generator=generator)],
                         clustered_points(num_queries - num_queries // 2, seed=2) * 1.1])
    found = knn_indices(queries, points, k)
    expected = brute_force_knn(queries, points, k)
    assert found.shape == expected.shape
    # The same neighbours, except where two distances tie within float32 rounding (then either may be kept).
    same_rows = (found.sort(dim=1).values == expected.sort(dim=1).values).all(dim=1)
    assert float(same_rows.double().mean()) > 0.99
    points64, queries64 = points.double(), queries.double()
    distances = (points64[found] - queries64[:, None]).norm(dim=-1)
    torch.testing.assert_close(distances, (points64[expected] - queries64[:, None]).norm(dim=-1), rtol=1e-6, atol=0)
    assert len(set(found[0].tolist())) == found.shape[1]
    assert bool((distances[:, 1:] >= distances[:, :-1] * (1 - 1e-6)).all())  # nearest first


@pytest.mark.parametrize("seed", range(4))
def test_first_free_best_equals_sequential_rule(seed):
    generator = torch.Generator().manual_seed(seed)
    num_items = [40, 300, 2000, 60][seed]
    groups = torch.randint(0, num_items, (500, 8), generator=generator)  # heavy overlap, repeated members
    scores = torch.randint(0, 5, (num_items,), generator=generator).float()  # many ties
    assert first_free_best(groups, scores).tolist() == sequential_first_free_best(groups, scores)


def test_sample_salient_equals_reference_pipeline():
    centers = clustered_points(2500, seed=3)
    scores = torch.rand(2500, generator=torch.Generator().manual_seed(4))
    selected = sample_salient(centers, scores, num_anchors=700, k=16, seed=11)
    anchors = torch.randperm(2500, generator=torch.Generator().manual_seed(11))[:700]
    chosen = sequential_first_free_best(brute_force_knn(centers[anchors], centers, 16), scores)
    assert selected.tolist() == sorted(c for c in chosen if c >= 0)
    assert len(selected) > 500  # a few groups are fully taken, most give one Gaussian


def test_sample_salient_hand_case():
    # Two tight clusters far apart; one anchor and k = 3: its own cluster's best Gaussian is the only one kept.
    centers = torch.tensor([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [9, 9, 9], [9.1, 9, 9], [9, 9.1, 9]])
    scores = torch.tensor([0.2, 0.9, 0.5, 0.3, 0.1, 0.8])
    for seed in range(6):
        assert sample_salient(centers, scores, num_anchors=1, k=3, seed=seed).tolist() in ([1], [5])
    # As many anchors as Gaussians: every anchor's group is its cluster, so all six are taken in turn.
    assert sample_salient(centers, scores, num_anchors=10, k=3, seed=0).tolist() == [0, 1, 2, 3, 4, 5]
    # Two anchors: each cluster's first anchor takes that cluster's best, unless both anchors share a cluster.
    picks = {tuple(sample_salient(centers, scores, num_anchors=2, k=3, seed=s).tolist()) for s in range(20)}
    assert picks <= {(1, 5), (1, 2), (3, 5)} and (1, 5) in picks


def test_sample_salient_seeded():
    centers = clustered_points(1000, seed=5)
    scores = torch.rand(1000, generator=torch.Generator().manual_seed(6))
    a = sample_salient(centers, scores, 100, k=8, seed=1)
    assert torch.equal(a, sample_salient(centers, scores, 100, k=8, seed=1))
    assert not torch.equal(a, sample_salient(centers, scores, 100, k=8, seed=2))
    assert sample_salient(centers[:0], scores[:0], 100).shape == (0,)


# ---- the pipeline, with a stand-in aggregation whose weights follow from the Gaussians by a known rule ----


def fake_aggregate(gaussians, views, tau, backend):
    """View i sees the Gaussians with x > i; weight = opacity * (1 - 0.05 i); a hit if >= tau."""
    assert backend == "auto"

    def hits():
        for i, _ in enumerate(views):
            weights = gaussians.opacities * (1 - 0.05 * i)
            ids = ((gaussians.means[:, 0] > i) & (weights >= tau)).nonzero().squeeze(1)
            yield i, SimpleNamespace(gaussian_ids=ids, weights=weights[ids], pixels=ids * 7)

    return aggregate_hits(len(gaussians), hits())


def scene(num=400, seed=7):
    generator = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.rand(num, 3, generator=generator) * 6,
        quats=torch.randn(num, 4, generator=generator),
        log_scales=torch.randn(num, 3, generator=generator) * 0.3 - 3,
        opacity_logits=torch.randn(num, generator=generator) * 2,
        sh=torch.zeros(num, 1, 3),
    )


def select(gaussians, views, config):
    """``select_map_gaussians`` with the stage settings of ``config``."""
    return select_map_gaussians(gaussians, views, config.method, config.split, config.aggregate, config.select)


@pytest.fixture
def stand_in_aggregation(monkeypatch):
    monkeypatch.setattr(sampling, "aggregate_weights", fake_aggregate)


def test_plug_pipeline(stand_in_aggregation):
    gaussians, views = scene(), list(range(5))
    config = BuildConfig.preset("plug", select={"anchors": 60, "k": 8, "seed": 3})
    selection = select(gaussians, views, config)
    reference = fake_aggregate(gaussians, views, 0.1, "auto")
    survivors = (reference.counts > 0).nonzero().squeeze(1)
    expected = survivors[sample_salient(gaussians.means[survivors], reference.psi[survivors], 60, 8, 3)]
    assert selection.input_ids.tolist() == expected.tolist()
    assert torch.equal(selection.gaussians.means, gaussians.means[expected])
    assert torch.equal(selection.weight_sets.weights, reference.select(expected).weights)
    assert bool((selection.parent_ids == -1).all())
    assert selection.counts == {
        "input": 400, "after_prefilter": len(survivors), "children": 0, "valid": len(survivors),
        "selected": len(expected),
    }
    assert set(selection.timings) == {"split", "pre_filter", "aggregation", "sampling"}


def test_split_pipeline(stand_in_aggregation):
    gaussians, views = scene(), list(range(5))
    config = BuildConfig.preset("split", select=SelectSettings(anchors=60, k=8, seed=3), **{"split.beta": 1.2})
    selection = select(gaussians, views, config)
    prefilter = fake_aggregate(gaussians, views, 0.1, "auto")
    survivors = (prefilter.counts > 0).nonzero().squeeze(1)
    children, _ = split_gaussians(gaussians[survivors], 1.2)
    child_sets = fake_aggregate(children, views, 0.1, "auto")
    psi_bar = parent_scores(child_sets.psi, len(survivors))
    parents = sample_salient(gaussians.means[survivors], psi_bar, 60, 8, 3)
    rows = [3 * p + c for p in parents.tolist() for c in range(3) if child_sets.counts[3 * p + c] > 0]
    assert 0 < len(rows) < 3 * len(parents)  # some side children are empty (their opacity is 1/6)
    assert selection.parent_ids.tolist() == [int(survivors[r // 3]) for r in rows]
    assert torch.equal(selection.gaussians.means, children.means[rows])
    assert torch.equal(selection.weight_sets.pixels, child_sets.select(torch.tensor(rows)).pixels)
    assert selection.counts == {
        "input": 400, "after_prefilter": len(survivors), "children": 3 * len(survivors),
        "valid": int((child_sets.counts > 0).sum()), "selected": len(rows),
    }


def test_nothing_visible_is_a_clear_error(stand_in_aggregation):
    gaussians = scene()
    gaussians.means[:, 0] -= 100  # behind every view of the stand-in
    with pytest.raises(FrameMismatchError, match="coordinate frame"):
        select(gaussians, [0, 1], BuildConfig.preset("plug"))


# ---- configuration ----


def test_presets_and_round_trip():
    split, plug = BuildConfig.preset("split"), BuildConfig.preset("plug")
    assert (plug.method, plug.select.anchors, plug.aggregate.tau, plug.select.k) == ("plug", 16384, 0.1, 32)
    assert (split.method, split.select.anchors, split.split.beta) == ("split", 32768, 1.4)
    fast = BuildConfig.preset("split-fast", select={"seed": 5})
    assert fast.method == "split" and fast.select.seed == 5 and fast.register.max_size < split.register.max_size
    assert fast.select.anchors == split.select.anchors  # a stage's dict replaces only its knobs given
    assert BuildConfig.from_dict(fast.to_dict()) == fast
    assert "select.anchors: 32768" in str(split)
    with pytest.raises(InvalidConfigError, match="no setting 'select.anchor'"):
        BuildConfig.from_dict({**plug.to_dict(), "select": {"anchor": 3}})
    with pytest.raises(InvalidConfigError, match="no setting 'anchor'"):
        BuildConfig.from_dict({**plug.to_dict(), "anchor": 3})


@pytest.mark.parametrize(
    "overrides", [{"split.beta": 1.8}, {"aggregate.tau": 0.0}, {"select.anchors": 0}, {"select.k": 2.5},
                  {"method": "dense"}, {"select.seed": "x"}, {"aggregate.backend": "opengl"},
                  {"register.sample_at": "corner"}, {"register.precision": "float16"}, {"register.extractor": ""}]
)
def test_invalid_settings(overrides):
    with pytest.raises(InvalidConfigError):
        BuildConfig.preset("split", **overrides)


# ---- the real pipeline (rasterizer included) on a small synthetic room ----


@pytest.mark.slow
@pytest.mark.parametrize(("method", "anchors"), [("plug", 1500), ("split", 3000)])
def test_pipeline_on_synthetic_room_prefers_surface_gaussians(method, anchors):
    from gsff_plugin.synthetic.artefacts import KINDS
    from gsff_plugin.synthetic.scene import make_scene

    scene = make_scene("tiny", render=False)
    gaussians, views = scene.gaussians, scene.train_views
    selection = select(gaussians, views, BuildConfig.preset(method, select={"anchors": anchors}))
    counts = selection.counts
    assert counts["input"] == len(gaussians) and counts["after_prefilter"] < counts["input"]
    assert counts["children"] == (3 * counts["after_prefilter"] if method == "split" else 0)
    assert counts["selected"] == len(selection.gaussians) == len(selection.weight_sets)
    assert bool((selection.weight_sets.counts > 0).all())
    surface = scene.labels == KINDS.index("surface")
    kept_surface = surface[selection.input_ids].float().mean()
    # Training artefacts (blobs, needles, duplicates, floaters, haze) are 7 % of the input and rare in the map.
    assert float(1 - kept_surface) < 0.25 * float(1 - surface.float().mean())
    if method == "split":
        parents, per_parent = torch.unique(selection.parent_ids, return_counts=True)
        assert len(parents) <= anchors and int(per_parent.max()) <= 3
        assert counts["selected"] > 1.5 * len(parents)  # most chosen parents keep several children
    else:
        assert counts["valid"] == counts["after_prefilter"]  # removing Gaussians only raises the others' weights
        assert counts["selected"] == len(torch.unique(selection.input_ids))
