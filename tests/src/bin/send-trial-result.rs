//! Sends one trial result to a sweep's coordinator exactly as a worker does (a query on the
//! trial's result key, through `MCP_ZENOH_CONFIG` like every node) and prints the
//! coordinator's acknowledgement. The multi-host test runs it on a cut worker's host to
//! replay that worker's late result under its expired lease.
//!   send-trial-result ROUTER SWEEP TRIAL LEASE WORKER
#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant};

use mcp_proto::codec;
use mcp_proto::keys::{self, Id};
use mcp_proto::msg::{ResultAck, TrialOutcome, TrialResult};
use zenoh::Wait;

fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    assert_eq!(
        a.len(),
        5,
        "usage: send-trial-result ROUTER SWEEP TRIAL LEASE WORKER"
    );
    let id = |s: &str| Id::new(s).unwrap();
    let r = TrialResult {
        sweep_id: id(&a[1]),
        trial_id: id(&a[2]),
        lease_id: id(&a[3]),
        worker_id: id(&a[4]),
        outcome: TrialOutcome::Done {
            score: 1.0,
            curve: vec![(0, 1.0)],
            stochastic_score: 1.0,
            mixture_score: None,
            score_by: Default::default(),
        },
    };
    let session = mcp_bus::open_client(&a[0]).unwrap();
    let key = keys::trial_result(Some(&r.sweep_id), Some(&r.trial_id));
    let t0 = Instant::now();
    // The coordinator may not be known to the router yet: ask until it answers.
    while t0.elapsed() < Duration::from_secs(30) {
        let replies = session
            .get(&key)
            .payload(codec::encode(&r).unwrap())
            .timeout(Duration::from_secs(5))
            .wait()
            .unwrap();
        if let Ok(reply) = replies.recv()
            && let Ok(sample) = reply.result()
        {
            let ack: ResultAck = codec::decode(&sample.payload().to_bytes()).unwrap();
            println!("ack: {ack:?}");
            return;
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    panic!("no answer from the coordinator within 30 s");
}
