"""The session against independent references: ``prefekf run`` (the host loop), the
method's own update for y = ½, a replay after a restart, the store's rows."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prefekf import run
from prefekf.app import AnnotationSession, Conflict, InvalidRequest, StoreError, posterior_digest
from prefekf.app.records import annotation_task
from prefekf.data.datasets import load_dataset, make_synthetic

from apphelpers import TINY, answer_all


def test_autopilot_session_equals_prefekf_run_step_by_step(make_session, tiny_config):
    s = make_session()
    answer_all(s, ["oracle"] * s.total)
    st = s.state()
    assert st["done"] and st["num_answers"] == s.total == 50
    assert s.next_query() is None
    ref = run(tiny_config)
    assert st["test_loglik"] == ref.final["test_loglik"]
    # the live curve: one point after the warm-up and after every label, as prefekf run's rows
    assert [v for _, v in st["curve"]] == [r["test_loglik"] for r in ref.rows]
    assert st["posterior_digest"] == posterior_digest(ref.state)
    rows = s.store.rows()
    assert [r["pair_index"] for r in rows if r["phase"] == "pool"] == [r["query_index"] for r in ref.rows[1:]]
    assert [r["label"] for r in rows if r["phase"] == "pool"] == [r["query_label"] for r in ref.rows[1:]]
    assert [r["acq_score"] for r in rows if r["phase"] == "pool"] == pytest.approx([r["query_score"] for r in ref.rows[1:]])


def test_restart_replays_to_the_same_posterior_and_continues(make_session, tmp_path):
    s = make_session("r.db")
    answer_all(s, ["left", "equal", "skip", "right", "oracle", "skip", "equal", "right", "left"])
    before = s.state()
    nxt = s.next_query()
    s.close()
    s2 = make_session("r.db")
    after = s2.state()
    assert after["posterior_digest"] == before["posterior_digest"] is not None
    assert after["num_answers"] == 9 and after["curve"] == before["curve"]
    q2 = s2.next_query()
    assert (q2.query_id, q2.index, q2.left) == (nxt.query_id, nxt.index, nxt.left)


def test_speculation_gives_bit_identical_posteriors(make_session):
    answers = ["left", "right", "oracle", "equal", "left", "skip", "right", "right", "equal", "left"]
    digests = []
    for name, spec in (("a.db", True), ("b.db", False)):
        s = make_session(name, speculate=spec)
        out = []
        for a in answers:
            q = s.next_query()
            s.answer(q.query_id, s.oracle_answer(q) if a == "oracle" else a)
            out.append(s.state()["posterior_digest"])
        digests.append(out)
    assert digests[0] == digests[1]


def test_equal_is_the_methods_update_with_y_one_half(make_session, tiny_engine):
    s = make_session()
    answer_all(s, ["oracle"] * 4)
    belief = s.belief()
    q = s.next_query()
    s.answer(q.query_id, "equal")
    got = s.belief()
    e = tiny_engine
    ref, _ = e.method.update(e.keys[1, 2], belief, e.task.pool_pair(q.index, label=0.5))
    np.testing.assert_allclose(np.asarray(got.mean), np.asarray(ref.mean), rtol=1e-5, atol=1e-7)
    for y in (0.0, 1.0):  # and it is neither hard label
        other, _ = e.method.update(e.keys[1, 2], belief, e.task.pool_pair(q.index, label=y))
        assert not np.allclose(np.asarray(other.mean), np.asarray(got.mean), atol=1e-6)
    assert s.store.rows()[-1]["label"] == 0.5 and s.store.rows()[-1]["answer"] == "equal"


def test_skip_makes_no_update_and_the_pair_never_comes_back(make_session):
    s = make_session()
    answer_all(s, ["oracle"] * 4)
    d0 = s.state()["posterior_digest"]
    q = s.next_query()
    s.answer(q.query_id, "skip")
    st = s.state()
    assert st["posterior_digest"] == d0 and st["num_answers"] == 5
    seen = [a.index for a in answer_all(s, ["oracle"] * (s.total - 5))]
    assert q.index not in seen
    row = [r for r in s.store.rows() if r["query_id"] == q.query_id][0]
    assert row["label"] is None and row["update_step"] is None


def test_warmup_skip_leaves_the_pair_out_of_the_belief(make_session, tiny_engine):
    s = make_session()
    qs = answer_all(s, ["left", "skip", "right", "left"])
    e = tiny_engine
    said = {0: "left", 2: "right", 3: "left"}
    y = np.zeros(4, np.float32)
    for k, a in said.items():
        y[qs[k].index] = 1.0 if (qs[k].left == "a") == (a == "left") else 0.0
    w = np.ones(4, np.float32)
    w[qs[1].index] = 0.0
    states = []
    for y_skipped in (0.0, 1.0):  # whatever its label, the skipped pair has no weight
        y[qs[1].index] = y_skipped
        pairs = jax.tree.map(jnp.asarray, e.task.pairs(e.task.warmup, y)._replace(w=w))
        states.append(e.compiled.init(e.k_init, pairs))
    belief = lambda st: posterior_digest((st.mean, st.cov, st.offset, st.basis))  # noqa: E731
    assert belief(states[0]) == belief(states[1])  # (a re-fitting filter keeps the pair, weight 0, in its buffer)
    assert s.state()["posterior_digest"] in {posterior_digest(st) for st in states}
    pairs = jax.tree.map(jnp.asarray, e.task.pairs(e.task.warmup, y))
    assert s.state()["posterior_digest"] != posterior_digest(e.compiled.init(e.k_init, pairs))


def test_undo_rebuilds_the_posterior_and_keeps_the_row(make_session):
    s = make_session()
    answer_all(s, ["oracle"] * 6)
    d6 = s.state()["posterior_digest"]
    q = s.next_query()
    s.answer(q.query_id, "left")
    assert s.state()["posterior_digest"] != d6
    assert s.undo() == {"step": 6, "undone": q.query_id}
    st = s.state()
    assert st["posterior_digest"] == d6 and st["num_answers"] == 6
    assert s.next_query().query_id == q.query_id  # the same pair is asked again
    undone = [r for r in s.store.rows(include_undone=True) if r["undone_at"] is not None]
    assert [r["query_id"] for r in undone] == [q.query_id]
    assert len(s.store.rows()) == 6


def test_repeats_conflicts_and_stale_queries_leave_the_store_unchanged(make_session):
    s = make_session()
    q = s.next_query()
    first = s.answer(q.query_id, "left", answer_id="11111111-aaaa")
    assert s.answer(q.query_id, "left", answer_id="11111111-aaaa") == first  # acknowledged again, stored once
    n = len(s.store.rows(include_undone=True))
    with pytest.raises(Conflict, match="already used for another answer"):
        s.answer(q.query_id, "right", answer_id="11111111-aaaa")
    with pytest.raises(Conflict, match="is not the current query"):
        s.answer(q.query_id, "left")
    with pytest.raises(InvalidRequest):
        s.answer(s.next_query().query_id, "sideways")
    with pytest.raises(InvalidRequest):
        s.next_query("no spaces allowed")
    with pytest.raises(Conflict, match="no answer to undo"):
        s.undo("somebody-else")
    assert len(s.store.rows(include_undone=True)) == n == 1


def test_each_annotator_has_a_posterior_unless_shared(make_session):
    s = make_session()
    answer_all(s, ["oracle"] * 5, annotator="ada")
    assert s.state("bob")["num_answers"] == 0 and s.state("ada")["num_answers"] == 5
    shared = make_session("shared.db", shared_posterior=True)
    qa, qb = shared.next_query("ada"), shared.next_query("bob")
    assert qa.index != qb.index and qa.posterior == qb.posterior == "*"
    shared.answer(qb.query_id, "left", annotator="bob")
    shared.answer(qa.query_id, "right", annotator="ada")
    st = shared.state("ada")
    assert st["num_answers"] == 2 and st["own_answers"] == 1 and st["shared_posterior"]


def test_reopening_with_other_settings_is_refused_naming_the_flag(make_session, tmp_path, tiny_config):
    make_session("x.db").close()
    with pytest.raises(StoreError, match=r"--num-samples 8 \(store\) vs 9 \(now\)"):
        AnnotationSession(tiny_config.replace(num_samples=9), tmp_path / "x.db")
    with pytest.raises(StoreError, match="--shared-posterior"):
        AnnotationSession(tiny_config, tmp_path / "x.db", shared_posterior=True)
    with pytest.raises(StoreError, match=r"--dataset-seed 0 \(store\) vs 1"):
        AnnotationSession(tiny_config.replace(dataset_seed=1), tmp_path / "x.db")
    with pytest.raises(StoreError, match="another dataset"):  # same settings, other data
        AnnotationSession(tiny_config, tmp_path / "x.db", dataset=make_synthetic(seed=1))


def test_second_session_on_the_same_store_is_refused(make_session):
    make_session("busy.db")
    with pytest.raises(StoreError, match="is serving this store"):
        make_session("busy.db")


def test_a_dataset_without_rewards_works_without_a_test_curve(tmp_path, rewardless_file):
    cfg = TINY | {"dataset": str(rewardless_file), "budget": 3, "warmup": 2}
    from prefekf import RunConfig

    config = RunConfig(**cfg)
    ds = load_dataset(rewardless_file, require_rewards=False)
    assert ds.rewards is None
    task = annotation_task(config, ds)
    assert np.isnan(task.pool_y).all() and task.dataset is ds
    s = AnnotationSession(config, tmp_path / "own.db", dataset=ds)
    try:
        q = s.next_query()
        with pytest.raises(InvalidRequest, match="no synthetic annotator"):
            s.oracle_answer(q)
        answer_all(s, ["left", "right", "equal", "left", "skip"])
        st = s.state()
        assert st["done"] and st["test_loglik"] is None and st["curve"] == [] and not st["has_test_labels"]
        assert st["posterior_digest"] is not None
    finally:
        s.close()


def test_amortised_scoring_session_equals_prefekf_run_and_replays(tmp_path):
    """With amortised scoring the draws carry over between passes: the session still
    follows `prefekf run`, speculation included, and a restart replays every pass."""
    from prefekf import RunConfig
    from prefekf.app import Engine

    config = RunConfig(**{**TINY, "budget": 12, "scoring": "amortised", "refresh_groups": 4})
    engine = Engine(config, annotation_task(config, make_synthetic(seed=0)))
    s = AnnotationSession(config, tmp_path / "a.db", engine=engine, annotator="ann")
    answer_all(s, ["oracle"] * s.total)
    ref = run(config)
    st = s.state()
    assert [v for _, v in st["curve"]] == [r["test_loglik"] for r in ref.rows]
    assert st["posterior_digest"] == posterior_digest(ref.state)
    s.close()
    s2 = AnnotationSession(config, tmp_path / "b.db", engine=engine, annotator="ann")
    answer_all(s2, ["left", "skip", "equal", "right"] * 2)
    before = (s2.state()["posterior_digest"], s2.next_query().index)
    s2.close()
    s3 = AnnotationSession(config, tmp_path / "b.db", engine=engine, annotator="ann")
    assert (s3.state()["posterior_digest"], s3.next_query().index) == before
    s3.close()
