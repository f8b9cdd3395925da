//! Round-trip latency of the bridge: `cargo run --release -p mcp-sim-bridge --example roundtrip`.
use std::time::Instant;

use mcp_sim_bridge::{BridgeConfig, SimWorker};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut w = SimWorker::spawn(&BridgeConfig::discover()?, "drawer-open", 4)?;
    let n = 2000;
    let t = Instant::now();
    for _ in 0..n {
        let _ = w.raw_request(serde_json::json!({"op": "bogus"}), &[]);
    }
    println!(
        "error-reply round trip: {:.1} µs",
        t.elapsed().as_secs_f64() / n as f64 * 1e6
    );
    for (name, amp) in [("zero", 0.0f32), ("random", 1.0)] {
        w.reset(&[0, 1, 2, 3])?;
        let mut x = 12345u32;
        let t = Instant::now();
        for _ in 0..499 {
            let a: Vec<f32> = (0..16)
                .map(|_| {
                    x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    amp * ((x >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0)
                })
                .collect();
            w.step(&a)?;
        }
        println!(
            "{name} actions: {:.0} env steps/s",
            499.0 * 4.0 / t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
