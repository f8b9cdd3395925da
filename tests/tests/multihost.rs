//! A sweep across hosts, as a user runs one on real machines (README, "Sweeps on several
//! machines"), on network namespaces joined by veth pairs on a private bridge: host `r`
//! runs the router, the coordinator and the recorder; hosts `w1` and `w2` a worker and an
//! evaluator each. Every connection is `tls/` with user/password authentication, from
//! `deploy/make-tls.sh`, each node with its own role's user, which the router's access
//! control limits to that role's keys (so the grants are enough for a real sweep). The namespaces have no route out, so no traffic leaves them.
//!
//! Faults: w1's link is cut mid-trial until the coordinator takes its trial back (zenoh's
//! 10 s session lease: the worker's liveliness token vanishes) and then restored — the
//! trial is leased again and finishes exactly once; the cut worker gives its lease up or has
//! its own late result refused, and that late result, replayed from w1 under the dead lease,
//! is refused twice alike.
//! Clients with a wrong password, without the CA, or on plain `tcp/` are refused.
//!
//! Needs root (for `ip netns`), as `.ci/run` has.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use mcp_integration::{Proc, mcp_bin, repo_root, small_dataset, wait_until};
use mcp_sweep::state::{Event, Journal, Status};

const ROUTER_IP: &str = "10.77.0.1";

fn sh(args: &[&str]) {
    let o = Command::new(args[0]).args(&args[1..]).output().unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_default()
}

/// A switch namespace with a bridge, and host namespaces plugged into it; all deleted
/// (with their veths) on drop.
struct Lab {
    tag: String,
    hosts: Vec<String>,
}

impl Lab {
    fn new(hosts: &[(&str, &str)]) -> Self {
        let uid = Command::new("id").arg("-u").output().unwrap();
        assert_eq!(
            String::from_utf8_lossy(&uid.stdout).trim(),
            "0",
            "the multi-host test builds network namespaces and needs root (CI runs as root)"
        );
        let tag = format!("m{}", std::process::id() % 100_000);
        let lab = Lab {
            tag: tag.clone(),
            hosts: hosts.iter().map(|(h, _)| format!("{tag}{h}")).collect(),
        };
        let sw = lab.switch();
        sh(&["ip", "netns", "add", &sw]);
        sh(&["ip", "-n", &sw, "link", "add", "br0", "type", "bridge"]);
        sh(&["ip", "-n", &sw, "link", "set", "br0", "up"]);
        for (h, ip) in hosts {
            let ns = lab.ns(h);
            let (inner, outer) = (format!("{tag}{h}i"), format!("{tag}{h}o"));
            sh(&["ip", "netns", "add", &ns]);
            sh(&[
                "ip", "link", "add", &inner, "type", "veth", "peer", "name", &outer,
            ]);
            sh(&["ip", "link", "set", &inner, "netns", &ns]);
            sh(&["ip", "link", "set", &outer, "netns", &sw]);
            sh(&["ip", "-n", &ns, "link", "set", &inner, "name", "eth0"]);
            sh(&[
                "ip",
                "-n",
                &ns,
                "addr",
                "add",
                &format!("{ip}/24"),
                "dev",
                "eth0",
            ]);
            sh(&["ip", "-n", &ns, "link", "set", "eth0", "up"]);
            sh(&["ip", "-n", &ns, "link", "set", "lo", "up"]);
            sh(&["ip", "-n", &sw, "link", "set", &outer, "master", "br0"]);
            sh(&["ip", "-n", &sw, "link", "set", &outer, "up"]);
        }
        lab
    }

    fn switch(&self) -> String {
        format!("{}sw", self.tag)
    }

    fn ns(&self, host: &str) -> String {
        format!("{}{host}", self.tag)
    }

    /// Cuts (`down`) or restores (`up`) a host's cable, at the switch.
    fn cable(&self, host: &str, state: &str) {
        sh(&[
            "ip",
            "-n",
            &self.switch(),
            "link",
            "set",
            &format!("{}{host}o", self.tag),
            state,
        ]);
    }

    /// `mcp args…` on `host`, reading the zenoh config `cfg`.
    fn mcp(&self, host: &str, cfg: &Path, args: &[&str]) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.ns(host)])
            .arg(mcp_bin())
            .args(args)
            .env("MCP_ZENOH_CONFIG", cfg)
            .env_remove("RUST_BACKTRACE");
        c
    }

    fn spawn(&self, host: &str, cfg: &Path, args: &[&str], log: &Path) -> Proc {
        Proc::spawn_cmd(self.mcp(host, cfg, args), log)
    }

    /// The routes of `host`, as `ip route` prints them.
    fn routes(&self, host: &str) -> String {
        let o = Command::new("ip")
            .args(["-n", &self.ns(host), "route"])
            .output()
            .unwrap();
        String::from_utf8_lossy(&o.stdout).into_owned()
    }
}

impl Drop for Lab {
    fn drop(&mut self) {
        for ns in self.hosts.iter().chain(std::iter::once(&self.switch())) {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
    }
}

fn journal_events(path: &Path) -> Vec<Event> {
    read(path)
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// The certificates, the router's config (with the roles' access control) and one client
/// config per role, made by the script users run; returns their directory.
fn make_tls(dir: &Path) -> PathBuf {
    let tls = dir.join("tls");
    let o = Command::new(repo_root().join("deploy/make-tls.sh"))
        .arg(&tls)
        .arg(ROUTER_IP)
        .env("MCP_BIN", mcp_bin())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    tls
}

#[test]
fn sweep_across_hosts_over_tls_survives_a_cut_link_and_refuses_strangers() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (data, _) = small_dataset(dir);
    let tls = make_tls(dir);
    let router_cfg = tls.join("router.json5");
    let cfg = |role: &str| tls.join(format!("client-{role}.json5"));
    let (coordinator_cfg, recorder_cfg, worker_cfg, evaluator_cfg, watcher_cfg) = (
        cfg("coordinator"),
        cfg("recorder"),
        cfg("worker"),
        cfg("evaluator"),
        cfg("watcher"),
    );
    // Declared before the nodes, so they are killed before the namespaces go.
    let lab = Lab::new(&[("r", ROUTER_IP), ("w1", "10.77.0.2"), ("w2", "10.77.0.3")]);
    for h in ["r", "w1", "w2"] {
        let routes = lab.routes(h);
        assert!(
            !routes.contains("default") && routes.lines().count() == 1,
            "{h} must reach only the private subnet: {routes}"
        );
    }
    let endpoint = format!("tls/{ROUTER_IP}:7447");
    let _router = lab.spawn(
        "r",
        &router_cfg,
        &["router", "--listen", &endpoint],
        &dir.join("router.log"),
    );
    wait_until(Duration::from_secs(20), || {
        read(&dir.join("router.log")).contains("router listening")
    });

    // Strangers are refused; the right credentials get in. Every node below uses its own
    // role's credentials, which the router's access control limits to that role's keys.
    let text = read(&watcher_cfg);
    let password = text
        .split("password: \"")
        .nth(1)
        .and_then(|s| s.split('"').next())
        .unwrap()
        .to_owned();
    let wrong_password = dir.join("wrong-password.json5");
    std::fs::write(&wrong_password, text.replace(&password, "not-the-password")).unwrap();
    let no_ca = dir.join("no-ca.json5");
    std::fs::write(
        &no_ca,
        format!("{{ transport: {{ auth: {{ usrpwd: {{ user: \"watcher\", password: \"{password}\" }} }} }} }}"),
    )
    .unwrap();
    let plain = format!("tcp/{ROUTER_IP}:7447");
    let attempts = [
        ("wrong password", &wrong_password, endpoint.as_str()),
        ("missing CA", &no_ca, endpoint.as_str()),
        ("plain tcp", &watcher_cfg, plain.as_str()),
        ("right credentials", &watcher_cfg, endpoint.as_str()),
    ];
    let children: Vec<_> = attempts
        .iter()
        .map(|(_, cfg, ep)| {
            lab.mcp("w2", cfg, &["watch", "--router", ep, "--timeout-s", "2"])
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for ((what, _, _), child) in attempts.iter().zip(children) {
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        if *what == "right credentials" {
            assert!(out.status.success(), "{what}: {err}");
        } else {
            assert!(!out.status.success(), "{what} was let in");
            assert!(
                err.contains("cannot reach the zenoh router"),
                "{what}: {err}"
            );
        }
    }

    // The sweep: two Oracle trials, one per worker host.
    let spec = dir.join("hosts.toml");
    std::fs::write(
        &spec,
        format!(
            "id = \"hosts\"\nseeds = [0, 1]\n[fixed]\ntask = \"drawer-open\"\ndata = \"{data}\"\n\
             algorithm = \"oracle\"\npreferences = 120\nsnapshot_every = 200\n\"iql.steps\" = 800\n"
        ),
    )
    .unwrap();
    let sdir = dir.join("sweep");
    let sd = sdir.display().to_string();
    let coord_log = dir.join("coordinator.log");
    let mut coord = lab.spawn(
        "r",
        &coordinator_cfg,
        &[
            "sweep",
            "start",
            &spec.display().to_string(),
            "--dir",
            &sd,
            "--router",
            &endpoint,
            // Above zenoh's 10 s session lease: while w1 is cut, the router's blocking
            // sends towards it hold up other hosts' traffic until that lease closes the
            // link (RESULTS, faults), so a shorter sweep lease would expire w2's too.
            "--lease-ms",
            "20000",
            "--max-attempts",
            "3",
            "--exit-when-finished",
        ],
        &coord_log,
    );
    let _recorder = lab.spawn(
        "r",
        &recorder_cfg,
        &[
            "recorder",
            "--router",
            &endpoint,
            "--dir",
            &sdir.join("runs").display().to_string(),
        ],
        &dir.join("recorder.log"),
    );
    let mut nodes = Vec::new();
    for w in ["w1", "w2"] {
        nodes.push(lab.spawn(
            w,
            &evaluator_cfg,
            &[
                "evaluator",
                "--router",
                &endpoint,
                "--id",
                &format!("ev-{w}"),
                "--episodes",
                "2",
                "--envs-per-worker",
                "2",
            ],
            &dir.join(format!("ev-{w}.log")),
        ));
        nodes.push(lab.spawn(
            w,
            &worker_cfg,
            &[
                "worker",
                "--router",
                &endpoint,
                "--sweep",
                "hosts",
                "--id",
                w,
                "--dir",
                &sd,
                "--threads",
                "1",
                "--eval-timeout-s",
                "300",
            ],
            &dir.join(format!("worker-{w}.log")),
        ));
    }

    // Cut w1 once its learner runs, until the coordinator takes the trial back.
    let journal = sdir.join("journal.jsonl");
    let w1_lease = || {
        journal_events(&journal).into_iter().find_map(|e| match e {
            Event::Leased {
                trial,
                lease_id,
                worker,
                ..
            } if worker.as_str() == "w1" => Some((trial, lease_id)),
            _ => None,
        })
    };
    wait_until(Duration::from_secs(300), || {
        w1_lease().is_some_and(|(t, _)| {
            read(&sdir.join("trials").join(t.as_str()).join("learner.log"))
                .contains("learner starting")
        })
    });
    let (trial, lease) = w1_lease().unwrap();
    lab.cable("w1", "down");
    let cut = Instant::now();
    wait_until(Duration::from_secs(60), || {
        journal_events(&journal)
            .iter()
            .any(|e| matches!(e, Event::Returned { lease_id, .. } if *lease_id == lease))
    });
    let returned_after = cut.elapsed();
    std::thread::sleep(Duration::from_secs(2));
    lab.cable("w1", "up");

    coord.wait_success(Duration::from_secs(900), &coord_log);
    let logs = || {
        [
            "coordinator.log",
            "worker-w1.log",
            "worker-w2.log",
            "ev-w1.log",
            "ev-w2.log",
        ]
        .iter()
        .map(|f| format!("== {f}\n{}", read(&dir.join(f))))
        .collect::<Vec<_>>()
        .join("\n")
    };
    let (_, state) = Journal::open(&journal).unwrap();
    let events = journal_events(&journal);
    let mut done: BTreeMap<String, usize> = BTreeMap::new();
    for e in &events {
        if let Event::Done { trial, .. } = e {
            *done.entry(trial.to_string()).or_default() += 1;
        }
    }
    assert_eq!(state.trials.len(), 2);
    for (id, t) in &state.trials {
        assert!(
            matches!(t.status, Status::Done { .. }),
            "{id}: {:?}\n{}",
            t.status,
            logs()
        );
        assert_eq!(
            done.get(id.as_str()),
            Some(&1),
            "{id} finished more than once"
        );
    }
    let leases = events
        .iter()
        .filter(|e| matches!(e, Event::Leased { trial: t, .. } if *t == trial))
        .count();
    assert!(
        leases >= 2,
        "the cut trial was not leased again\n{}",
        logs()
    );
    // The cut worker either noticed it had lost the lease and gave the trial up, or (when the
    // run's evaluations arrived before its next renewal) had its own late result refused.
    let w1_log = read(&dir.join("worker-w1.log"));
    let gave_up = w1_log.contains(&format!("lease {lease} lost"));
    let refused = w1_log.contains(&format!("{trial}: result refused"));
    assert!(gave_up || refused, "{}", logs());

    // Its late result, sent from w1 under the expired lease, is refused — twice alike — and
    // changes nothing.
    let lines = read(&journal).lines().count();
    // The coordinator exited with the sweep: a new one resumes the journal to answer.
    let resumed_log = dir.join("coordinator-2.log");
    let _coord2 = lab.spawn(
        "r",
        &coordinator_cfg,
        &["sweep", "resume", "--dir", &sd, "--router", &endpoint],
        &resumed_log,
    );
    wait_until(Duration::from_secs(30), || {
        read(&resumed_log).contains("journal")
    });
    for _ in 0..2 {
        let out = Command::new("ip")
            .args(["netns", "exec", &lab.ns("w1")])
            .arg(env!("CARGO_BIN_EXE_send-trial-result"))
            .args([&endpoint, "hosts", trial.as_str(), lease.as_str(), "w1"])
            .env("MCP_ZENOH_CONFIG", &worker_cfg)
            .output()
            .unwrap();
        let said = String::from_utf8_lossy(&out.stdout);
        assert!(
            said.contains("ack: Refused") && said.contains("does not hold it"),
            "late result: {said}{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    assert_eq!(
        read(&journal).lines().count(),
        lines,
        "a refused result was journaled"
    );
    println!(
        "w1 cut for {:?} (trial {trial} returned after {returned_after:?}); both trials done once; \
         the cut worker {}",
        returned_after + Duration::from_secs(2),
        if gave_up {
            "gave its lease up"
        } else {
            "had its late result refused"
        }
    );
}
