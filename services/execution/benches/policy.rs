//! Walking policy step, native and tract-onnx, on recorded-like inputs.
//!
//! Prints median and p99 of both paths, writes them to
//! `target/cybo-bench/policy.json` for `tests/peers/policy_onnxruntime.py`.
//! For instruction-count profiling, `CYBO_POLICY_STEPS=<n>` shortens the
//! timed run and `CYBO_BENCH_STATS_ONLY=1` skips the criterion part.
//!
//! Every step is timed on its own with `Instant`, native and tract-onnx
//! alternating, so the p99 includes whatever the machine does meanwhile
//! (preemption, a busy neighbour). Before the timed run both paths take
//! [`WARMUP_STEPS`] untimed steps on the same observations (first-touch page
//! faults, tract's lazily allocated scratch space, the allocator reaching its
//! steady state), then go back to their initial recurrent state, so the timed
//! steps see exactly the inputs and states they saw without the warm-up.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use criterion::{Criterion, criterion_group, criterion_main};
use cybo_execution::onnx::TractPolicy;
use cybo_execution::policy::{LstmState, NativePolicy, OBS_DIM};
use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

/// Untimed steps per path before the timed run (see the module docs).
const WARMUP_STEPS: usize = 1000;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn obs(k: usize) -> [f32; OBS_DIM] {
    let mut o = [0.0f32; OBS_DIM];
    for (i, v) in o.iter_mut().enumerate() {
        *v = (0.37 * (i as f32) + 0.05 * k as f32).sin() * 0.5;
    }
    o
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() as f64 - 1.0) * q).round() as usize]
}

fn bench(c: &mut Criterion) {
    let pt = std::fs::read(
        root().join("../../crates/cybo-g1/third_party/unitree/unitree_rl_gym/deploy/pre_train/g1/motion.pt"),
    )
    .unwrap();
    let onnx = std::fs::read(root().join("data/g1_motion_policy.onnx")).unwrap();
    let mut native = NativePolicy::from_torchscript_zip(&pt).unwrap();
    let mut tract = TractPolicy::from_onnx_bytes(&onnx).unwrap();
    let n = std::env::var("CYBO_POLICY_STEPS").ok().and_then(|v| v.parse().ok()).filter(|&n| n > 0).unwrap_or(20_000);
    for k in 0..WARMUP_STEPS {
        let o = obs(k);
        black_box(native.forward(black_box(&o)));
        black_box(tract.forward(black_box(&o), None).unwrap());
    }
    native.reset_to_initial();
    tract.set_state(LstmState::zeros());
    let mut tn = Vec::with_capacity(n);
    let mut tt = Vec::with_capacity(n);
    for k in 0..n {
        let o = obs(k);
        let t0 = Instant::now();
        black_box(native.forward(black_box(&o)));
        tn.push(t0.elapsed().as_secs_f64());
        let t0 = Instant::now();
        black_box(tract.forward(black_box(&o), None).unwrap());
        tt.push(t0.elapsed().as_secs_f64());
    }
    if let Some(path) = std::env::var_os("CYBO_POLICY_TRACE") {
        let lines: String = tn.iter().zip(&tt).map(|(a, b)| format!("{:.0} {:.0}\n", a * 1e9, b * 1e9)).collect();
        std::fs::write(path, lines).unwrap();
    }
    let (nm, np) = (quantile(&mut tn.clone(), 0.5), quantile(&mut tn, 0.99));
    let (tm, tp) = (quantile(&mut tt.clone(), 0.5), quantile(&mut tt, 0.99));
    println!(
        "policy step over {n} steps: native median {:.2} µs p99 {:.2} µs; tract-onnx median {:.2} µs p99 {:.2} µs",
        nm * 1e6,
        np * 1e6,
        tm * 1e6,
        tp * 1e6
    );
    let dir = root().join("../../target/cybo-bench");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("policy.json"),
        format!("{{\"steps\":{n},\"native_median_s\":{nm},\"native_p99_s\":{np},\"tract_median_s\":{tm},\"tract_p99_s\":{tp}}}\n"),
    )
    .unwrap();
    if std::env::var_os("CYBO_BENCH_STATS_ONLY").is_some() {
        return;
    }
    // observations precomputed, so only the step is timed
    let inputs: Vec<[f32; OBS_DIM]> = (0..1024).map(obs).collect();
    let mut k = 0usize;
    c.bench_function("policy_step_native", |b| {
        b.iter(|| {
            k = (k + 1) % inputs.len();
            native.forward(&inputs[k])
        })
    });
    c.bench_function("policy_step_tract_onnx", |b| {
        b.iter(|| {
            k = (k + 1) % inputs.len();
            tract.forward(&inputs[k], None).unwrap()
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
