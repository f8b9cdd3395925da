//! Round trips, and decoding garbage: never a panic, always a typed error.

#![allow(clippy::unwrap_used)] // tests fail loudly by design

use std::collections::BTreeMap;

use mcp_proto::*;
use proptest::prelude::*;

fn id(s: &str) -> Id {
    Id::new(s).unwrap()
}

fn snapshot() -> PolicySnapshot {
    PolicySnapshot {
        run_id: id("run-1"),
        step: 5000,
        scheduled: true,
        algorithm: "mcp".into(),
        task: "drawer-open-v3".into(),
        arch: PolicyArch {
            obs_dim: 3,
            act_dim: 2,
            hidden: vec![256, 256, 256],
            activation: Activation::Relu,
            log_std_min: -5.0,
            log_std_max: 2.0,
            head: PolicyHead::TanhGaussian,
        },
        norm: NormStats {
            mean: vec![0.0, 1.0, 2.0],
            std: vec![1.0, 0.5, 1e-3],
        },
        weights_format: "test".into(),
        weights: (0..=255).collect(),
        created_unix_ms: 1,
        mixture: vec![vec![1, 2, 3]],
    }
}

fn eval_result() -> EvalResult {
    EvalResult {
        run_id: id("run-1"),
        step: 10,
        protocol: EvalProtocol::Lire,
        episodes: 2,
        success_rate: 0.5,
        mean_return: 1234.5,
        episode_lengths: vec![500, 120],
        stochastic_success_rate: 0.0,
        stochastic_mean_return: 0.0,
        stochastic_episode_lengths: vec![500, 120],
        wall_s: 3.0,
        evaluator_id: id("eval-0"),
        seed: 7,
        snapshot_unix_ms: 1_700_000_000_000,
        started_unix_ms: 1_700_000_000_250,
        mixture: Some(MixtureResult {
            members: 2,
            picks: vec![1, 1],
            success_rate: 0.5,
            mean_return: 10.0,
            stochastic_success_rate: 0.0,
            stochastic_mean_return: 1.0,
        }),
        score_by: ScoreBy::Return,
    }
}

#[test]
fn binary_round_trip() {
    let s = snapshot();
    let bytes = encode(&s).unwrap();
    assert_eq!(
        peek_header(&bytes).unwrap().kind,
        MessageKind::PolicySnapshot
    );
    assert_eq!(decode::<PolicySnapshot>(&bytes).unwrap(), s);

    let lease = LeaseReply::Granted(Lease {
        lease_id: id("l1"),
        worker_id: id("w1"),
        trial: TrialSpec {
            sweep_id: id("s"),
            trial_id: id("t0"),
            seed: 3,
            params: BTreeMap::from([
                ("lambda1".to_owned(), ParamValue::Float(10.0)),
                ("task".to_owned(), ParamValue::Str("sweep".into())),
                ("n".to_owned(), ParamValue::Int(500)),
                ("relative".to_owned(), ParamValue::Bool(false)),
            ]),
        },
        attempt: 1,
        expires_unix_ms: 99,
    });
    assert_eq!(
        decode::<LeaseReply>(&encode(&lease).unwrap()).unwrap(),
        lease
    );
}

#[test]
fn json_round_trip_and_fields() {
    let r = eval_result();
    let bytes = encode_json(&r).unwrap();
    let v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
    assert_eq!(v["schema"], SCHEMA_VERSION);
    assert_eq!(v["kind"], "eval_result");
    assert_eq!(v["success_rate"], 0.5);
    assert!(v["stochastic_success_rate"].is_number());
    assert_eq!(decode_json::<EvalResult>(&bytes).unwrap(), r);
}

#[test]
fn wrong_version_kind_and_values_are_rejected() {
    let mut bytes = encode(&snapshot()).unwrap();
    bytes[4] = 9;
    assert!(matches!(
        decode::<PolicySnapshot>(&bytes),
        Err(ProtoError::WrongSchema {
            found: 9,
            expected: SCHEMA_VERSION
        })
    ));

    let bytes = encode(&snapshot()).unwrap();
    assert!(matches!(
        decode::<EvalClaim>(&bytes),
        Err(ProtoError::WrongKind { .. })
    ));

    let mut trailing = bytes.clone();
    trailing.push(0);
    assert!(matches!(
        decode::<PolicySnapshot>(&trailing),
        Err(ProtoError::Malformed { .. })
    ));

    let mut bad = snapshot();
    bad.norm.std[1] = 0.0;
    let err = decode::<PolicySnapshot>(&encode(&bad).unwrap()).unwrap_err();
    assert!(matches!(err, ProtoError::Invalid { .. }), "{err}");

    let mut bad = eval_result();
    bad.success_rate = f64::NAN;
    // NaN cannot be written as JSON at all; over bincode it is caught by validation.
    assert!(
        encode_json(&bad).is_err()
            || decode_json::<EvalResult>(&encode_json(&bad).unwrap()).is_err()
    );
    bad.success_rate = 1.5;
    assert!(matches!(
        decode_json::<EvalResult>(&encode_json(&bad).unwrap()),
        Err(ProtoError::Invalid { .. })
    ));

    let mut v: serde_json::Value =
        serde_json::from_slice(&encode_json(&eval_result()).unwrap()).unwrap();
    // A result of the schema-1 layout (one evaluation mode) is refused, not misread.
    v["schema"] = 1.into();
    assert!(matches!(
        decode_json::<EvalResult>(&serde_json::to_vec(&v).unwrap()),
        Err(ProtoError::WrongSchema { found: 1, .. })
    ));
    v["schema"] = SCHEMA_VERSION.into();
    v["kind"] = "heartbeat".into();
    assert!(matches!(
        decode_json::<EvalResult>(&serde_json::to_vec(&v).unwrap()),
        Err(ProtoError::WrongKind { .. })
    ));
    assert!(decode_json::<EvalResult>(b"\x00\xffgarbage").is_err());
}

fn decode_all(bytes: &[u8]) {
    // Each must return, Ok or Err, without panicking or allocating without bound.
    let _ = decode::<PolicySnapshot>(bytes);
    let _ = decode::<TrainingMetrics>(bytes);
    let _ = decode::<EvalRequest>(bytes);
    let _ = decode::<EvalClaim>(bytes);
    let _ = decode::<EvalResult>(bytes);
    let _ = decode::<TrialSpec>(bytes);
    let _ = decode::<LeaseRequest>(bytes);
    let _ = decode::<LeaseReply>(bytes);
    let _ = decode::<TrialResult>(bytes);
    let _ = decode::<SweepProgress>(bytes);
    let _ = decode::<Heartbeat>(bytes);
    let _ = decode_json::<TrainingMetrics>(bytes);
    let _ = decode_json::<EvalResult>(bytes);
    let _ = decode_json::<Heartbeat>(bytes);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn garbage_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        decode_all(&bytes);
    }

    #[test]
    fn garbage_behind_a_valid_header_never_panics(
        kind in 1u8..=11,
        body in proptest::collection::vec(any::<u8>(), 0..512),
    ) {
        let mut bytes = b"MCPW\x01\x00".to_vec();
        bytes.push(kind);
        bytes.extend(body);
        decode_all(&bytes);
    }

    #[test]
    fn mutated_snapshots_never_panic(pos in 0usize..400, val in any::<u8>(), cut in 0usize..400) {
        let mut bytes = encode(&snapshot()).unwrap();
        let p = pos % bytes.len();
        bytes[p] = val;
        decode_all(&bytes);
        bytes.truncate(cut % bytes.len());
        decode_all(&bytes);
    }

    #[test]
    fn metrics_round_trip(step in 0u64..1_000_000, sps in 0.0f64..1e6, loss in -1e9f64..1e9) {
        let m = TrainingMetrics {
            run_id: id("r"),
            step,
            total_steps: 1_000_000,
            phase: "mcp".into(),
            steps_per_s: sps,
            wall_s: 1.0,
            snapshot_every: 5000,
            values: BTreeMap::from([("loss".to_owned(), loss)]),
        };
        prop_assert_eq!(decode_json::<TrainingMetrics>(&encode_json(&m).unwrap()).unwrap(), m.clone());
        prop_assert_eq!(decode::<TrainingMetrics>(&encode(&m).unwrap()).unwrap(), m);
    }
}

#[test]
fn metrics_schedule_lists_every_scheduled_step() {
    let mut m = TrainingMetrics {
        run_id: id("r"),
        step: 0,
        total_steps: 12_000,
        phase: "mcp".into(),
        steps_per_s: 0.0,
        wall_s: 0.0,
        snapshot_every: 5000,
        values: BTreeMap::new(),
    };
    assert_eq!(m.schedule(), Some(vec![0, 5000, 10_000, 12_000]));
    m.total_steps = 10_000;
    assert_eq!(m.schedule(), Some(vec![0, 5000, 10_000]));
    m.snapshot_every = 0;
    assert_eq!(m.schedule(), None);
    // A metrics message from a tool that does not know the field still decodes.
    let json = format!(
        r#"{{"schema":{SCHEMA_VERSION},"kind":"training_metrics","run_id":"r","step":1,"total_steps":2,"phase":"mcp","steps_per_s":1.0,"wall_s":1.0,"values":{{}}}}"#
    );
    assert_eq!(
        decode_json::<TrainingMetrics>(json.as_bytes())
            .unwrap()
            .snapshot_every,
        0
    );
}
