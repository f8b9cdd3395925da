//! Roles on the bus: a router with the access control `deploy/make-tls.sh` writes (one user
//! per role, `mcp bus-acl`), over TLS on loopback. A forged snapshot from an evaluator, a
//! forged result from a learner, anything from an observer, and a worker posing as the
//! coordinator are all denied at the router, while the same messages from the right role
//! get through (so the denials are not a dead bus).
#![allow(clippy::unwrap_used)]

use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mcp_integration::{Proc, free_port, mcp_bin, repo_root, wait_until};
use mcp_proto::keys::{self, Id};
use zenoh::Wait;

type Seen = Arc<Mutex<BTreeSet<String>>>;

fn listen(session: &zenoh::Session, key: &str) -> (Seen, zenoh::pubsub::Subscriber<()>) {
    let seen: Seen = Arc::default();
    let s2 = seen.clone();
    let sub = mcp_bus::subscribe(session, key, move |k, _| {
        s2.lock().unwrap().insert(k.to_owned());
    })
    .unwrap();
    (seen, sub)
}

fn put(session: &zenoh::Session, key: &str) {
    // The router drops a denied put; the sender is not told (zenoh's ACL is silent).
    session.put(key, b"x".to_vec()).wait().unwrap();
}

#[test]
fn each_role_may_send_only_on_its_own_keys() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let tls = dir.join("tls");
    let o = std::process::Command::new(repo_root().join("deploy/make-tls.sh"))
        .arg(&tls)
        .arg("127.0.0.1")
        .env("MCP_BIN", mcp_bin())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let port = free_port();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let mut cmd = mcp_integration::mcp();
    cmd.args(["router", "--listen", &endpoint])
        .env("MCP_ZENOH_CONFIG", tls.join("router.json5"));
    let log = dir.join("router.log");
    let _router = Proc::spawn_cmd(cmd, &log);
    wait_until(Duration::from_secs(20), || {
        std::fs::read_to_string(&log)
            .unwrap_or_default()
            .contains("router listening")
    });
    let open = |role: &str| {
        mcp_bus::open_client_with(&tls.join(format!("client-{role}.json5")), &endpoint).unwrap()
    };

    let run = Id::new("roles").unwrap();
    // Senders are sessions of their own: a session's puts also reach its own subscribers
    // without passing the router.
    let (evaluator, evaluator2, learner, recorder, watcher, watcher2) = (
        open("evaluator"),
        open("evaluator"),
        open("learner"),
        open("recorder"),
        open("watcher"),
        open("watcher"),
    );
    let (ev_snaps, _s1) = listen(&evaluator, &keys::snapshot(Some(&run), None));
    let (ev_claims, _s2) = listen(&evaluator, &keys::eval_claim(Some(&run), None));
    let (rec_evals, _s3) = listen(&recorder, &keys::eval_result(Some(&run), None));
    let (watch_snaps, _s4) = listen(&watcher, &keys::snapshot(Some(&run), None));
    let (watch_evals, _s5) = listen(&watcher, &keys::eval_result(Some(&run), None));
    std::thread::sleep(Duration::from_secs(1)); // declarations reach the router

    // Allowed: the learner's snapshot, the evaluator's result and claim.
    put(&learner, &keys::snapshot(Some(&run), Some(1)));
    put(&evaluator2, &keys::eval_result(Some(&run), Some(1)));
    put(&evaluator2, &keys::eval_claim(Some(&run), Some(1)));
    // Forged: a snapshot from an evaluator, a result and a claim from a learner, a result
    // and a snapshot from an observer.
    put(&evaluator2, &keys::snapshot(Some(&run), Some(2)));
    put(&learner, &keys::eval_result(Some(&run), Some(2)));
    put(&learner, &keys::eval_claim(Some(&run), Some(2)));
    put(&watcher2, &keys::eval_result(Some(&run), Some(3)));
    put(&watcher2, &keys::snapshot(Some(&run), Some(3)));
    wait_until(Duration::from_secs(10), || {
        ev_snaps.lock().unwrap().len() == 1
            && rec_evals.lock().unwrap().len() == 1
            && ev_claims.lock().unwrap().len() == 1
    });
    std::thread::sleep(Duration::from_secs(1)); // anything forged would be here by now
    let only = |seen: &Seen, key: String| {
        let s = seen.lock().unwrap();
        assert_eq!(*s, BTreeSet::from([key]), "{s:?}");
    };
    only(&ev_snaps, keys::snapshot(Some(&run), Some(1)));
    only(&rec_evals, keys::eval_result(Some(&run), Some(1)));
    only(&ev_claims, keys::eval_claim(Some(&run), Some(1)));
    // An observer reads results, but may not subscribe to snapshots at all.
    only(&watch_evals, keys::eval_result(Some(&run), Some(1)));
    assert!(watch_snaps.lock().unwrap().is_empty());

    // A worker posing as the coordinator gets no lease requests; the coordinator does.
    let sweep = Id::new("roles-sweep").unwrap();
    let lease_key = keys::lease_request(Some(&sweep));
    let ask = |session: &zenoh::Session| {
        mcp_bus::query_others(session, &lease_key, Duration::from_secs(2))
            .unwrap()
            .len()
    };
    let impostor = open("worker");
    let answer = |q: zenoh::query::Query| {
        let _ = q.reply(q.key_expr().clone(), b"lease".to_vec()).wait();
    };
    let fake = mcp_bus::declare_queryable(&impostor, &lease_key, answer).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let worker = open("worker");
    assert_eq!(ask(&worker), 0, "a worker answered lease requests");
    drop(fake);
    let coordinator = open("coordinator");
    let _real = mcp_bus::declare_queryable(&coordinator, &lease_key, answer).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(ask(&worker), 1, "the coordinator's answer did not arrive");
}
