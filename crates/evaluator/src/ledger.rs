//! Who evaluates which snapshot: the claim protocol, as pure state (no networking), so it
//! can be tested exhaustively and every evaluator runs the same rules.
//!
//! **Protocol.** Every evaluator sees every scheduled snapshot, every claim and every result.
//! A snapshot is *open* while it has no result and no claim by a live evaluator.
//!
//! 1. An idle evaluator takes the oldest open snapshot and publishes `Propose`.
//! 2. It *settles* at once when it ranks first ([`rank`]) among the live evaluators it
//!    believes idle — none of them holds a `Started` claim on an open snapshot — or when no
//!    other evaluator is alive ([`Ledger::first_among_idle`]): that is the one the others
//!    would let win, so waiting would only add the window to every evaluation's start
//!    (rendezvous hashing over the live idle evaluators). Otherwise it settles after the
//!    claim window (a few hundred ms, well above the bus latency), by which time the first
//!    in rank has usually started. Settling: among the live claimants a `Started` claim
//!    wins, the lowest rank among several; among proposals the lowest rank wins. The winner
//!    publishes `Started` and evaluates; the others publish `Release` and pick something
//!    else. Everyone computes the same winner from the same claims.
//! 3. The result is published only by the snapshot's owner at the end of its evaluation
//!    ([`Ledger::holds`]). Two evaluators whose views of who is idle differed (a result or a
//!    token still on its way) may both start; their `Started` claims cross in milliseconds
//!    while an evaluation takes seconds, so the one of higher rank sees it lost, drops its
//!    result and releases. The result, once published, closes the snapshot for good.
//! 4. When an evaluator's liveliness token disappears (it died, or lost the network for the
//!    10 s lease), its claims vanish and its snapshots are open again: whoever is idle next
//!    takes them. An evaluator that shuts down cleanly publishes `Release` first.
//!
//! 5. When this evaluator loses the router it proposes and settles nothing until the link is
//!    back and a rejoin grace has passed (peers reconnect seconds apart). Every token
//!    vanishes when the router does, so after a peer's token vanished it also waits a
//!    moment before taking that peer's snapshots, until it knows whose link went. On reconnection
//!    it re-publishes its live claims and the results it finished since
//!    [`resend_cutoff_ms`](mcp_bus::resend_cutoff_ms) (they may have gone nowhere), and asks
//!    again for everyone's results, claims and stored snapshots. Whenever a peer appears it
//!    re-publishes its live claims, so a peer that rejoins first learns what is taken.
//!
//! Each scheduled snapshot's result is therefore published exactly once, unless two
//! `Started` claims take longer than a whole evaluation to cross on the bus; the recorder
//! then keeps the first result and logs the duplicate. Work spreads because only idle evaluators
//! propose; among idle ones the rank is a hash, so concurrent snapshots split evenly.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use mcp_proto::keys::Id;
use mcp_proto::msg::{ClaimKind, EvalClaim, EvalResult, PolicySnapshot};

/// A snapshot's identity: (run, step).
pub type Key = (Id, u64);

/// The stable rank of `evaluator` for snapshot `key` (lower wins): 64-bit FNV-1a over the
/// three identifiers, finished with the splitmix64 mixer (FNV alone keeps ids that differ
/// in one letter correlated across steps), the same on every machine and Rust version.
pub fn rank(evaluator: &Id, key: &Key) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        h ^= 0xff;
        h = h.wrapping_mul(0x0100_0000_01b3);
    };
    eat(evaluator.as_str().as_bytes());
    eat(key.0.as_str().as_bytes());
    eat(&key.1.to_le_bytes());
    h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^ (h >> 31)
}

#[derive(Debug, Default)]
struct Entry {
    snapshot: Option<Arc<PolicySnapshot>>,
    /// Live claims: `Propose` or `Started` (a `Release` removes the claim).
    claims: BTreeMap<Id, ClaimKind>,
    result: Option<EvalResult>,
    /// This evaluator could not evaluate it (bad weights, wrong task); others may.
    unusable: Option<String>,
}

/// What settling a proposal decided.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Settle {
    /// This evaluator won: publish `Started` and evaluate.
    Start,
    /// Someone else has it (or it is done): publish `Release`.
    Yield { to: Option<Id> },
}

/// One evaluator's view of every snapshot, claim and result it has seen.
#[derive(Debug)]
pub struct Ledger {
    me: Id,
    alive: BTreeSet<Id>,
    entries: BTreeMap<Key, Entry>,
}

impl Ledger {
    pub fn new(me: Id) -> Self {
        Self {
            me,
            alive: BTreeSet::new(),
            entries: BTreeMap::new(),
        }
    }

    pub fn me(&self) -> &Id {
        &self.me
    }

    fn is_live(&self, id: &Id) -> bool {
        *id == self.me || self.alive.contains(id)
    }

    /// A scheduled snapshot arrived (live or fetched from a store); returns whether it is new
    /// to this ledger. Unscheduled snapshots are ignored.
    pub fn on_snapshot(&mut self, snap: Arc<PolicySnapshot>) -> bool {
        if !snap.scheduled {
            return false;
        }
        let e = self
            .entries
            .entry((snap.run_id.clone(), snap.step))
            .or_default();
        let new = e.snapshot.is_none() && e.result.is_none();
        if e.result.is_none() {
            e.snapshot = Some(snap);
        }
        new
    }

    /// Another evaluator's (or an echo of our own) claim.
    pub fn on_claim(&mut self, c: &EvalClaim) {
        if c.evaluator_id == self.me {
            return; // our own claims are tracked by propose/settle/release
        }
        let e = self.entries.entry((c.run_id.clone(), c.step)).or_default();
        if e.result.is_some() {
            return;
        }
        match c.kind {
            ClaimKind::Release => {
                e.claims.remove(&c.evaluator_id);
            }
            kind => {
                e.claims.insert(c.evaluator_id.clone(), kind);
            }
        }
    }

    /// A result closes the snapshot; returns false when one was already known (a duplicate).
    pub fn on_result(&mut self, r: EvalResult) -> bool {
        let e = self.entries.entry((r.run_id.clone(), r.step)).or_default();
        if e.result.is_some() {
            return false;
        }
        e.claims.clear();
        e.snapshot = None; // the weights are no longer needed
        e.result = Some(r);
        true
    }

    pub fn on_alive(&mut self, id: Id) {
        self.alive.insert(id);
    }

    /// An evaluator is gone: drop its claims; returns the snapshots that became open.
    pub fn on_gone(&mut self, id: &Id) -> Vec<Key> {
        self.alive.remove(id);
        let mut freed = Vec::new();
        for (k, e) in &mut self.entries {
            if e.claims.remove(id).is_some() && e.result.is_none() {
                freed.push(k.clone());
            }
        }
        freed
    }

    /// The claimant that holds `key` now, among live evaluators (this one included).
    pub fn owner(&self, key: &Key) -> Option<Id> {
        let e = self.entries.get(key)?;
        let live = e.claims.iter().filter(|(id, _)| self.is_live(id));
        let started = live
            .clone()
            .filter(|(_, k)| **k == ClaimKind::Started)
            .min_by_key(|(id, _)| rank(id, key));
        started
            .or_else(|| live.min_by_key(|(id, _)| rank(id, key)))
            .map(|(id, _)| id.clone())
    }

    /// Whether `id` holds a `Started` claim on a snapshot that has no result yet (it is
    /// evaluating, as far as this ledger knows).
    fn is_busy(&self, id: &Id) -> bool {
        self.entries
            .values()
            .any(|e| e.result.is_none() && e.claims.get(id) == Some(&ClaimKind::Started))
    }

    /// Rule 2's fast path: this evaluator may settle `key` without waiting the claim window,
    /// because it ranks first among the live evaluators it believes idle (itself included),
    /// or is alone.
    pub fn first_among_idle(&self, key: &Key) -> bool {
        let mine = rank(&self.me, key);
        self.alive
            .iter()
            .filter(|id| **id != self.me && !self.is_busy(id))
            .all(|id| rank(id, key) > mine)
    }

    /// Rule 3: whether this evaluator still owns `key` and may publish its result.
    pub fn holds(&self, key: &Key) -> bool {
        self.entries.get(key).is_some_and(|e| e.result.is_none())
            && self.owner(key).as_ref() == Some(&self.me)
    }

    /// The oldest (lowest step, then run) open snapshot this evaluator can take.
    pub fn next_open(&self) -> Option<Key> {
        self.entries
            .iter()
            .filter(|(k, e)| {
                e.snapshot.is_some()
                    && e.result.is_none()
                    && e.unusable.is_none()
                    && self.owner(k).is_none()
            })
            .min_by_key(|((run, step), _)| (*step, run.clone()))
            .map(|(k, _)| k.clone())
    }

    fn claim(&self, key: &Key, kind: ClaimKind, unix_ms: u64) -> EvalClaim {
        EvalClaim {
            run_id: key.0.clone(),
            step: key.1,
            evaluator_id: self.me.clone(),
            kind,
            unix_ms,
        }
    }

    /// Step 1: propose to evaluate `key`; returns the claim to publish.
    pub fn propose(&mut self, key: &Key, unix_ms: u64) -> EvalClaim {
        let me = self.me.clone();
        self.entries
            .entry(key.clone())
            .or_default()
            .claims
            .insert(me, ClaimKind::Propose);
        self.claim(key, ClaimKind::Propose, unix_ms)
    }

    /// Step 2: after the claim window, decide; returns the decision and the claim to publish.
    pub fn settle(&mut self, key: &Key, unix_ms: u64) -> (Settle, EvalClaim) {
        let done = self.entries.get(key).is_none_or(|e| e.result.is_some());
        let owner = self.owner(key);
        if !done && owner.as_ref() == Some(&self.me) {
            if let Some(e) = self.entries.get_mut(key) {
                e.claims.insert(self.me.clone(), ClaimKind::Started);
            }
            (Settle::Start, self.claim(key, ClaimKind::Started, unix_ms))
        } else {
            let c = self.release(key, unix_ms);
            (Settle::Yield { to: owner }, c)
        }
    }

    /// Withdraw this evaluator's claim on `key`; returns the `Release` to publish.
    pub fn release(&mut self, key: &Key, unix_ms: u64) -> EvalClaim {
        if let Some(e) = self.entries.get_mut(key) {
            e.claims.remove(&self.me);
        }
        self.claim(key, ClaimKind::Release, unix_ms)
    }

    /// This evaluator cannot evaluate `key`; it will not propose it again.
    pub fn mark_unusable(&mut self, key: &Key, reason: String) {
        self.entries.entry(key.clone()).or_default().unusable = Some(reason);
    }

    pub fn snapshot(&self, key: &Key) -> Option<Arc<PolicySnapshot>> {
        self.entries.get(key)?.snapshot.clone()
    }

    pub fn result(&self, key: &Key) -> Option<&EvalResult> {
        self.entries.get(key)?.result.as_ref()
    }

    /// This evaluator's live claims (answered to late joiners' queries).
    pub fn my_claims(&self, unix_ms: u64) -> Vec<EvalClaim> {
        self.entries
            .iter()
            .filter_map(|(k, e)| {
                e.claims
                    .get(&self.me)
                    .map(|kind| self.claim(k, *kind, unix_ms))
            })
            .collect()
    }

    /// This evaluator's own results that finished at or after `cutoff_unix_ms` (re-sent after
    /// a reconnection: they may have been published into a dead link).
    pub fn my_results_since(&self, cutoff_unix_ms: u64) -> Vec<&EvalResult> {
        self.results()
            .filter(|r| {
                r.evaluator_id == self.me
                    && r.started_unix_ms + (r.wall_s * 1000.0) as u64 >= cutoff_unix_ms
            })
            .collect()
    }

    /// Every result seen (answered to late joiners' queries).
    pub fn results(&self) -> impl Iterator<Item = &EvalResult> {
        self.entries.values().filter_map(|e| e.result.as_ref())
    }

    /// Snapshots known and not yet evaluated by anyone.
    pub fn pending(&self) -> usize {
        self.entries
            .values()
            .filter(|e| e.snapshot.is_some() && e.result.is_none())
            .count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mcp_proto::msg::{Activation, EvalProtocol, NormStats, PolicyArch, PolicyHead};

    fn id(s: &str) -> Id {
        Id::new(s).unwrap()
    }

    fn snap(run: &str, step: u64) -> Arc<PolicySnapshot> {
        Arc::new(PolicySnapshot {
            run_id: id(run),
            step,
            scheduled: true,
            algorithm: "mcp".into(),
            task: "drawer-open".into(),
            arch: PolicyArch {
                obs_dim: 1,
                act_dim: 1,
                hidden: vec![1],
                activation: Activation::Relu,
                log_std_min: -5.0,
                log_std_max: 2.0,
                head: PolicyHead::TanhGaussian,
            },
            norm: NormStats {
                mean: vec![0.0],
                std: vec![1.0],
            },
            weights_format: "x".into(),
            weights: vec![1],
            created_unix_ms: 0,
            mixture: Vec::new(),
        })
    }

    fn result(run: &str, step: u64, by: &str) -> EvalResult {
        EvalResult {
            run_id: id(run),
            step,
            protocol: EvalProtocol::Authors,
            episodes: 1,
            success_rate: 1.0,
            mean_return: 1.0,
            episode_lengths: vec![10],
            stochastic_success_rate: 0.0,
            stochastic_mean_return: 0.0,
            stochastic_episode_lengths: vec![10],
            wall_s: 0.1,
            evaluator_id: id(by),
            seed: 0,
            snapshot_unix_ms: 0,
            started_unix_ms: 0,
            mixture: None,
            score_by: Default::default(),
        }
    }

    /// A small in-memory bus: every claim a ledger publishes reaches all others.
    struct Cluster {
        nodes: Vec<Ledger>,
    }

    impl Cluster {
        fn new(names: &[&str]) -> Self {
            let mut nodes: Vec<Ledger> = names.iter().map(|n| Ledger::new(id(n))).collect();
            for l in &mut nodes {
                for n in names {
                    l.on_alive(id(n));
                }
            }
            Self { nodes }
        }
        fn broadcast_claim(&mut self, from: usize, c: &EvalClaim) {
            for (i, l) in self.nodes.iter_mut().enumerate() {
                if i != from {
                    l.on_claim(c);
                }
            }
        }
        fn snapshot(&mut self, s: Arc<PolicySnapshot>) {
            for l in &mut self.nodes {
                l.on_snapshot(s.clone());
            }
        }
    }

    #[test]
    fn concurrent_proposals_end_with_exactly_one_winner() {
        // Every pair of evaluators, many snapshots: all propose at once, all settle.
        for step in 0..200u64 {
            let mut c = Cluster::new(&["ev-a", "ev-b", "ev-c"]);
            c.snapshot(snap("run", step));
            let key = (id("run"), step);
            let claims: Vec<EvalClaim> = (0..3).map(|i| c.nodes[i].propose(&key, 1)).collect();
            for (i, cl) in claims.iter().enumerate() {
                c.broadcast_claim(i, cl);
            }
            let decisions: Vec<Settle> = (0..3).map(|i| c.nodes[i].settle(&key, 2).0).collect();
            let winners = decisions.iter().filter(|d| **d == Settle::Start).count();
            assert_eq!(winners, 1, "step {step}: {decisions:?}");
        }
    }

    /// Rule 2's fast path: of the idle evaluators exactly one may settle at once, and it is
    /// the one the window would have chosen; a busy evaluator does not count.
    #[test]
    fn exactly_one_idle_evaluator_starts_without_the_window_and_it_is_the_windows_winner() {
        for step in 0..200u64 {
            let mut c = Cluster::new(&["ev-a", "ev-b", "ev-c"]);
            let key = (id("run"), step);
            c.snapshot(snap("run", step));
            let fast: Vec<usize> = (0..3)
                .filter(|&i| c.nodes[i].first_among_idle(&key))
                .collect();
            assert_eq!(fast.len(), 1, "step {step}: {fast:?}");
            // All propose; after the window the same one wins.
            let claims: Vec<EvalClaim> = (0..3).map(|i| c.nodes[i].propose(&key, 1)).collect();
            for (i, cl) in claims.iter().enumerate() {
                c.broadcast_claim(i, cl);
            }
            let won: Vec<usize> = (0..3)
                .filter(|&i| c.nodes[i].settle(&key, 2).0 == Settle::Start)
                .collect();
            assert_eq!(won, fast, "step {step}");
        }
        // An evaluator busy on another snapshot is not waited for.
        let mut c = Cluster::new(&["ev-a", "ev-b"]);
        let busy_key = (id("run"), 1);
        c.snapshot(snap("run", 1));
        let p = c.nodes[0].propose(&busy_key, 1);
        c.broadcast_claim(0, &p);
        let (_, started) = c.nodes[0].settle(&busy_key, 2);
        c.broadcast_claim(0, &started);
        for step in 2..50u64 {
            assert!(
                c.nodes[1].first_among_idle(&(id("run"), step)),
                "step {step}"
            );
        }
    }

    /// Rule 3: two evaluators that both started (their views of who is idle differed) end
    /// with one result: the one of higher rank sees the other's `Started` and stops holding.
    #[test]
    fn crossed_started_claims_leave_one_holder_and_it_is_the_lower_rank() {
        for step in 0..100u64 {
            let mut c = Cluster::new(&["ev-a", "ev-b"]);
            let key = (id("run"), step);
            c.snapshot(snap("run", step));
            let starts: Vec<EvalClaim> = (0..2)
                .map(|i| {
                    c.nodes[i].propose(&key, 1);
                    c.nodes[i].settle(&key, 1).1
                })
                .collect();
            // Each settled alone (its view had no rival), so both started …
            assert!(starts.iter().all(|s| s.kind == ClaimKind::Started));
            for (i, s) in starts.iter().enumerate() {
                c.broadcast_claim(i, s);
            }
            // … and once the claims have crossed exactly one still holds the snapshot.
            let holders: Vec<usize> = (0..2).filter(|&i| c.nodes[i].holds(&key)).collect();
            assert_eq!(holders.len(), 1, "step {step}");
            let lower = if rank(&id("ev-a"), &key) < rank(&id("ev-b"), &key) {
                0
            } else {
                1
            };
            assert_eq!(holders, vec![lower], "step {step}");
            // A result closes it for both.
            let r = result("run", step, if lower == 0 { "ev-a" } else { "ev-b" });
            for n in &mut c.nodes {
                n.on_result(r.clone());
                assert!(!n.holds(&key));
            }
        }
    }

    #[test]
    fn concurrent_work_spreads_over_evaluators() {
        let mut wins = [0usize; 2];
        for i in 0..400u64 {
            // Ids that differ in one letter, steps on a regular schedule: the worst case.
            let step = 1500 * i;
            let mut c = Cluster::new(&["eval-a", "eval-b"]);
            let key = (id("run"), step);
            c.snapshot(snap("run", step));
            let ca = c.nodes[0].propose(&key, 1);
            let cb = c.nodes[1].propose(&key, 1);
            c.broadcast_claim(0, &ca);
            c.broadcast_claim(1, &cb);
            for (i, w) in wins.iter_mut().enumerate() {
                if c.nodes[i].settle(&key, 2).0 == Settle::Start {
                    *w += 1;
                }
            }
        }
        assert_eq!(wins[0] + wins[1], 400);
        assert!(wins[0] > 150 && wins[1] > 150, "{wins:?}");
    }

    #[test]
    fn started_claim_is_not_taken_over_and_dies_with_its_owner() {
        let mut c = Cluster::new(&["ev-a", "ev-b"]);
        let key = (id("run"), 5000);
        c.snapshot(snap("run", 5000));
        let p = c.nodes[0].propose(&key, 1);
        c.broadcast_claim(0, &p);
        let (d, s) = c.nodes[0].settle(&key, 2);
        assert_eq!(d, Settle::Start);
        c.broadcast_claim(0, &s);
        // B must not take it, whatever its rank.
        assert_eq!(c.nodes[1].next_open(), None);
        assert_eq!(c.nodes[1].owner(&key), Some(id("ev-a")));
        // A late proposal by B loses against a Started claim even if B ranks better.
        let late = c.nodes[1].propose(&key, 3);
        c.broadcast_claim(1, &late);
        assert!(matches!(c.nodes[1].settle(&key, 4).0, Settle::Yield { .. }));
        // A dies mid-evaluation: the snapshot is open again for B.
        assert_eq!(c.nodes[1].on_gone(&id("ev-a")), vec![key.clone()]);
        assert_eq!(c.nodes[1].next_open(), Some(key.clone()));
        // B evaluates it; the result closes it everywhere.
        let p = c.nodes[1].propose(&key, 5);
        assert_eq!(c.nodes[1].settle(&key, 6).0, Settle::Start);
        drop(p);
        assert!(c.nodes[1].on_result(result("run", 5000, "ev-b")));
        assert!(
            !c.nodes[1].on_result(result("run", 5000, "ev-a")),
            "duplicate"
        );
        assert_eq!(c.nodes[1].next_open(), None);
        assert_eq!(c.nodes[1].pending(), 0);
    }

    #[test]
    fn release_reopens_and_results_close() {
        let mut c = Cluster::new(&["ev-a", "ev-b"]);
        let key = (id("r"), 0);
        c.snapshot(snap("r", 0));
        let p = c.nodes[0].propose(&key, 1);
        c.broadcast_claim(0, &p);
        assert_eq!(c.nodes[1].next_open(), None);
        let r = c.nodes[0].release(&key, 2);
        c.broadcast_claim(0, &r);
        assert_eq!(c.nodes[1].next_open(), Some(key.clone()));
        c.nodes[1].on_result(result("r", 0, "ev-b"));
        assert_eq!(c.nodes[1].next_open(), None);
        // A snapshot fetched again after its result does not reopen it.
        assert!(!c.nodes[1].on_snapshot(snap("r", 0)));
        assert_eq!(c.nodes[1].next_open(), None);
    }

    #[test]
    fn claims_of_unknown_or_dead_evaluators_do_not_block() {
        let mut l = Ledger::new(id("ev-a"));
        let key = (id("r"), 10);
        l.on_snapshot(snap("r", 10));
        // A claim from an evaluator that is not alive (died before we joined).
        l.on_claim(&EvalClaim {
            run_id: id("r"),
            step: 10,
            evaluator_id: id("ghost"),
            kind: ClaimKind::Started,
            unix_ms: 0,
        });
        assert_eq!(l.next_open(), Some(key.clone()));
        // Once it is seen alive its claim counts.
        l.on_alive(id("ghost"));
        assert_eq!(l.next_open(), None);
    }

    #[test]
    fn oldest_first_and_unusable_skipped() {
        let mut l = Ledger::new(id("ev"));
        l.on_snapshot(snap("b", 2000));
        l.on_snapshot(snap("a", 4000));
        l.on_snapshot(snap("c", 2000));
        assert_eq!(l.next_open(), Some((id("b"), 2000)));
        l.mark_unusable(&(id("b"), 2000), "bad".into());
        assert_eq!(l.next_open(), Some((id("c"), 2000)));
        let mut unscheduled = (*snap("z", 1)).clone();
        unscheduled.scheduled = false;
        assert!(!l.on_snapshot(Arc::new(unscheduled)));
    }

    #[test]
    fn a_rejoining_peer_relearns_claims_and_only_recent_own_results_are_resent() {
        // A and B both saw snapshot 10; B started it; then the router went away and A saw B
        // gone, which opened the snapshot in A's view.
        let (mut a, mut b) = (Ledger::new(id("ev-a")), Ledger::new(id("ev-b")));
        a.on_alive(id("ev-b"));
        b.on_alive(id("ev-a"));
        let key = (id("r"), 10);
        for l in [&mut a, &mut b] {
            l.on_snapshot(snap("r", 10));
        }
        let p = b.propose(&key, 1);
        a.on_claim(&p);
        let (d, started) = b.settle(&key, 2);
        assert_eq!(d, Settle::Start);
        a.on_claim(&started);
        assert_eq!(a.next_open(), None);
        a.on_gone(&id("ev-b"));
        assert_eq!(
            a.next_open(),
            Some(key.clone()),
            "B's claim vanished with its token"
        );
        // B is back: its re-published live claims close the snapshot again for A.
        a.on_alive(id("ev-b"));
        for c in b.my_claims(3) {
            a.on_claim(&c);
        }
        assert_eq!(a.next_open(), None);
        assert_eq!(a.owner(&key), Some(id("ev-b")));
        // Results: only B's own, and only those finished since the cutoff, are re-sent.
        let mut old = result("r", 0, "ev-b");
        old.started_unix_ms = 1_000;
        let mut recent = result("r", 10, "ev-b");
        recent.started_unix_ms = 50_000;
        let mut others = result("r", 20, "ev-a");
        others.started_unix_ms = 60_000;
        for r in [old, recent, others] {
            b.on_result(r);
        }
        let resent: Vec<u64> = b.my_results_since(40_000).iter().map(|r| r.step).collect();
        assert_eq!(resent, vec![10]);
    }
}
