//! **mcp-bus** — the Zenoh plumbing every node shares (SPEC §6): one router, every other node
//! a client with explicit endpoints and multicast scouting off; snapshots published with
//! `CongestionControl::Block`; a learner's store of scheduled snapshots answered by a queryable.
//!
//! Sessions use zenoh's blocking API (`Wait`), so nodes need no async runtime of their own.

use mcp_proto::codec;
use mcp_proto::keys::{self, Id};
use mcp_proto::msg::{PolicySnapshot, TrainingMetrics};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use thiserror::Error;
use zenoh::Wait;
use zenoh::qos::CongestionControl;

#[derive(Debug, Error)]
pub enum BusError {
    #[error("zenoh config `{key}`: {problem}")]
    Config { key: String, problem: String },
    #[error(
        "cannot reach the zenoh router at {endpoint}: {problem} (is `mcp router` running there?)"
    )]
    Connect { endpoint: String, problem: String },
    #[error("zenoh {op} on `{key}`: {problem}")]
    Op {
        op: &'static str,
        key: String,
        problem: String,
    },
    #[error("encoding a message: {0}")]
    Codec(#[from] mcp_proto::ProtoError),
}

pub type Result<T, E = BusError> = std::result::Result<T, E>;

fn set(config: &mut zenoh::Config, key: &str, json5: &str) -> Result<()> {
    config
        .insert_json5(key, json5)
        .map_err(|e| BusError::Config {
            key: key.into(),
            problem: e.to_string(),
        })
}

/// Client config: connect to `endpoint` only, no scouting, retry the first connection for
/// `connect_timeout_ms` before giving up.
pub fn client_config(endpoint: &str) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    set(&mut c, "mode", "\"client\"")?;
    set(
        &mut c,
        "connect/endpoints",
        &serde_json::to_string(&[endpoint]).unwrap_or_default(),
    )?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "connect/timeout_ms", "10000")?;
    set(&mut c, "connect/exit_on_failure", "true")?;
    Ok(c)
}

/// Router config listening on `listen` (e.g. `tcp/127.0.0.1:7447`).
pub fn router_config(listen: &str) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    set(&mut c, "mode", "\"router\"")?;
    set(
        &mut c,
        "listen/endpoints",
        &serde_json::to_string(&[listen]).unwrap_or_default(),
    )?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    Ok(c)
}

/// Start a router in this process; it routes until the returned session is dropped.
pub fn open_router(listen: &str) -> Result<zenoh::Session> {
    zenoh::open(router_config(listen)?)
        .wait()
        .map_err(|e| BusError::Connect {
            endpoint: listen.into(),
            problem: e.to_string(),
        })
}

/// A client session to the router.
pub fn open_client(endpoint: &str) -> Result<zenoh::Session> {
    zenoh::open(client_config(endpoint)?)
        .wait()
        .map_err(|e| BusError::Connect {
            endpoint: endpoint.into(),
            problem: e.to_string(),
        })
}

/// A learner's connection: publishes snapshots and metrics, and serves its snapshot store.
pub struct Bus {
    session: zenoh::Session,
    stores: Vec<(Arc<AtomicBool>, std::thread::JoinHandle<()>)>,
}

impl std::fmt::Debug for Bus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bus")
            .field("zid", &self.session.zid())
            .finish_non_exhaustive()
    }
}

impl Bus {
    pub fn connect(endpoint: &str) -> Result<Self> {
        Ok(Self {
            session: open_client(endpoint)?,
            stores: Vec::new(),
        })
    }

    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Put an encoded snapshot on `run/{run}/snapshot/{step}`, blocking rather than dropping
    /// it under congestion.
    pub fn publish_snapshot(&self, snap: &PolicySnapshot, encoded: Vec<u8>) -> Result<()> {
        let key = keys::snapshot(&snap.run_id, Some(snap.step));
        self.session
            .put(&key, encoded)
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| BusError::Op {
                op: "put",
                key,
                problem: e.to_string(),
            })
    }

    /// Put training metrics as JSON on `run/{run}/metrics`.
    pub fn publish_metrics(&self, m: &TrainingMetrics) -> Result<()> {
        let key = keys::metrics(&m.run_id);
        let json = codec::encode_json(m)?;
        self.session
            .put(&key, json)
            .wait()
            .map_err(|e| BusError::Op {
                op: "put",
                key,
                problem: e.to_string(),
            })
    }

    /// Answer queries on `run/{run}/snapshot/*` from the `.snap` files in `dir` (file names
    /// `step-NNNNNNNNN.snap`), so an evaluator that joins late can fetch what it missed. Only
    /// scheduled snapshots are answered.
    pub fn serve_store(&mut self, run: &Id, dir: PathBuf) -> Result<()> {
        let key = keys::snapshot(run, None);
        let queryable = self
            .session
            .declare_queryable(&key)
            .wait()
            .map_err(|e| BusError::Op {
                op: "declare_queryable",
                key: key.clone(),
                problem: e.to_string(),
            })?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let run = run.clone();
        let handle = std::thread::Builder::new()
            .name("snapshot-store".into())
            .spawn(move || {
                while !flag.load(Ordering::Relaxed) {
                    let query = match queryable.recv_timeout(std::time::Duration::from_millis(200)) {
                        Ok(Some(q)) => q,
                        Ok(None) => continue,
                        Err(_) => break,
                    };
                    let wanted = query.key_expr().clone();
                    for (step, path) in stored_snapshots(&dir) {
                        let k = keys::snapshot(&run, Some(step));
                        let Ok(ke) = zenoh::key_expr::KeyExpr::try_from(k.clone()) else { continue };
                        if !wanted.intersects(&ke) {
                            continue;
                        }
                        let Ok(bytes) = std::fs::read(&path) else { continue };
                        match codec::decode::<PolicySnapshot>(&bytes) {
                            Ok(s) if s.scheduled => {
                                if let Err(e) = query.reply(ke, bytes).wait() {
                                    tracing::warn!(key = %k, "store reply failed: {e}");
                                }
                            }
                            Ok(_) => {}
                            Err(e) => tracing::warn!(path = %path.display(), "unreadable snapshot in store: {e}"),
                        }
                    }
                }
            })
            .map_err(|e| BusError::Op { op: "spawn store", key: key.clone(), problem: e.to_string() })?;
        self.stores.push((stop, handle));
        Ok(())
    }

    /// Stop serving and close the session.
    pub fn close(mut self) -> Result<()> {
        for (stop, h) in self.stores.drain(..) {
            stop.store(true, Ordering::Relaxed);
            let _ = h.join();
        }
        self.session.close().wait().map_err(|e| BusError::Op {
            op: "close",
            key: String::new(),
            problem: e.to_string(),
        })
    }
}

/// `(step, path)` of every `step-N.snap` in `dir`, by step.
pub fn stored_snapshots(dir: &Path) -> Vec<(u64, PathBuf)> {
    let mut out: Vec<(u64, PathBuf)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let p = e.path();
            let name = p.file_name()?.to_str()?;
            let step = name
                .strip_prefix("step-")?
                .strip_suffix(".snap")?
                .parse()
                .ok()?;
            Some((step, p))
        })
        .collect();
    out.sort();
    out
}

/// Fetch every stored snapshot of `run` from its learner (a late evaluator's catch-up).
pub fn fetch_snapshots(
    session: &zenoh::Session,
    run: &Id,
    timeout: std::time::Duration,
) -> Result<Vec<PolicySnapshot>> {
    let key = keys::snapshot(run, None);
    let replies = session
        .get(&key)
        .timeout(timeout)
        .wait()
        .map_err(|e| BusError::Op {
            op: "get",
            key: key.clone(),
            problem: e.to_string(),
        })?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        match reply.result() {
            Ok(sample) => match codec::decode::<PolicySnapshot>(&sample.payload().to_bytes()) {
                Ok(s) => out.push(s),
                Err(e) => {
                    tracing::warn!(key = %sample.key_expr(), "dropping undecodable snapshot reply: {e}")
                }
            },
            Err(e) => tracing::warn!("error reply to {key}: {e:?}"),
        }
    }
    out.sort_by_key(|s| s.step);
    out.dedup_by_key(|s| s.step);
    Ok(out)
}
