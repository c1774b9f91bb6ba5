//! Walking policy step, native and tract-onnx, on recorded-like inputs.
//!
//! Prints median and p99 of both paths, writes them to
//! `target/cybo-bench/policy.json` for `tests/peers/policy_onnxruntime.py`.
//! For instruction-count profiling, `CYBO_POLICY_STEPS=<n>` shortens the
//! timed run and `CYBO_BENCH_STATS_ONLY=1` skips the criterion part.
//!
//! Every step is timed on its own with `Instant`, native and tract-onnx
//! alternating, so the p99 includes whatever the machine does meanwhile
//! (preemption, a busy neighbour).
//!
//! Two more timed items in the same loop are the host's floors, each sized
//! before the timed run to take as long as tract-onnx's median step: plain
//! arithmetic (a serial xorshift chain: no memory traffic, nothing to
//! allocate), and one sum over a buffer the size of the policy's weights
//! (124.6 KB, what a step must read) padded with the same arithmetic. Their
//! p99 is what this machine adds to work of that length that reads nothing,
//! and that reads the weights once; where tract-onnx's tail is near the
//! second's, the tail is the host's, not the runtime's.
//!
//! With `CYBO_POLICY_COLD=<n>`, each of the four items also takes `n` steps
//! timed right after a read of 128 MB (which leaves none of its code or
//! data in any cache level) and their medians are printed: what a step
//! costs when the machine has evicted everything it uses.
//!
//! Before the timed run both paths take [`WARMUP_STEPS`] untimed steps on the same observations (first-touch page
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

/// f32 values of the policy's weights and biases: LSTM gates 256 × (47 +
/// 64) + 256, then 32 × 64 + 32 and 12 × 32 + 12.
const WEIGHT_VALUES: usize = 256 * 111 + 256 + 32 * 64 + 32 + 12 * 32 + 12;

/// `n` rounds of a serial xorshift chain: fixed work with no memory
/// traffic (each round needs the one before it).
#[inline(never)]
fn fixed_work(n: u64, mut x: u64) -> u64 {
    for _ in 0..n {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
    }
    x
}

/// One sum over `weights` (eight lanes), then `n` rounds of [`fixed_work`].
#[inline(never)]
fn sweep_then_work(weights: &[f32], n: u64, x: u64) -> f32 {
    let mut lanes = [0.0f32; 8];
    for chunk in weights.chunks_exact(8) {
        for (l, w) in lanes.iter_mut().zip(chunk) {
            *l += w;
        }
    }
    lanes.iter().sum::<f32>() + fixed_work(n, x) as f32
}

/// Rounds `n` for which `work(n)` takes `target` seconds at the median
/// (`work(0)` may take longer: then 0).
fn rounds_for(target: f64, work: impl Fn(u64, u64)) -> u64 {
    let median_of = |n: u64| {
        let mut t: Vec<f64> = (0..501)
            .map(|k| {
                let t0 = Instant::now();
                work(n, k);
                t0.elapsed().as_secs_f64()
            })
            .collect();
        quantile(&mut t, 0.5)
    };
    let base = median_of(0);
    let mut n = 1000u64;
    for _ in 0..4 {
        // the part that grows with n, scaled to the time left over
        let per_round = ((median_of(n) - base) / n as f64).max(1e-12);
        n = ((target - base) / per_round).round().clamp(0.0, 1e9) as u64;
        if n == 0 {
            break;
        }
    }
    n
}

/// `n` steps of each item, each right after a read of 128 MB (one load
/// per cache line): the medians of steps that find nothing in any cache.
fn cold_steps(
    n: usize,
    native: &mut NativePolicy,
    tract: &mut TractPolicy,
    rounds: u64,
    weights: &[f32],
    sweep_rounds: u64,
) {
    let evict: Vec<u64> = vec![1; 16 << 20];
    let flush = || black_box(evict.iter().step_by(8).sum::<u64>());
    let mut t = [vec![], vec![], vec![], vec![]];
    for k in 0..n {
        let o = obs(k);
        let mut timed = |i: usize, step: &mut dyn FnMut()| {
            flush();
            let t0 = Instant::now();
            step();
            t[i].push(t0.elapsed().as_secs_f64());
        };
        timed(0, &mut || {
            black_box(native.forward(black_box(&o)));
        });
        timed(1, &mut || {
            black_box(tract.forward(black_box(&o), None).unwrap());
        });
        timed(2, &mut || {
            black_box(fixed_work(black_box(rounds), k as u64));
        });
        timed(3, &mut || {
            black_box(sweep_then_work(black_box(weights), black_box(sweep_rounds), k as u64));
        });
    }
    let [a, b, c, d] = t.map(|mut v| quantile(&mut v, 0.5) * 1e6);
    println!(
        "cold (after a 128 MB read), medians of {n}: native {a:.2} µs, tract-onnx {b:.2} µs, arithmetic floor {c:.2} µs, weights-read floor {d:.2} µs"
    );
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
    // tract-onnx's median step now, for the host's floor (module docs)
    let mut warm: Vec<f64> = (0..WARMUP_STEPS)
        .map(|k| {
            let o = obs(k);
            let t0 = Instant::now();
            black_box(tract.forward(black_box(&o), None).unwrap());
            t0.elapsed().as_secs_f64()
        })
        .collect();
    let target = quantile(&mut warm, 0.5);
    let rounds = rounds_for(target, |n, k| {
        black_box(fixed_work(black_box(n), k));
    });
    let weights: Vec<f32> = (0..WEIGHT_VALUES).map(|i| (i as f32 * 0.37).sin()).collect();
    let sweep_rounds = rounds_for(target, |n, k| {
        black_box(sweep_then_work(black_box(&weights), black_box(n), k));
    });
    if let Some(cold) = std::env::var("CYBO_POLICY_COLD").ok().and_then(|v| v.parse::<usize>().ok()) {
        cold_steps(cold, &mut native, &mut tract, rounds, &weights, sweep_rounds);
    }
    native.reset_to_initial();
    tract.set_state(LstmState::zeros());
    let mut tn = Vec::with_capacity(n);
    let mut tt = Vec::with_capacity(n);
    let mut tf = Vec::with_capacity(n);
    let mut tw = Vec::with_capacity(n);
    for k in 0..n {
        let o = obs(k);
        let t0 = Instant::now();
        black_box(native.forward(black_box(&o)));
        tn.push(t0.elapsed().as_secs_f64());
        let t0 = Instant::now();
        black_box(tract.forward(black_box(&o), None).unwrap());
        tt.push(t0.elapsed().as_secs_f64());
        let t0 = Instant::now();
        black_box(fixed_work(black_box(rounds), k as u64));
        tf.push(t0.elapsed().as_secs_f64());
        let t0 = Instant::now();
        black_box(sweep_then_work(black_box(&weights), black_box(sweep_rounds), k as u64));
        tw.push(t0.elapsed().as_secs_f64());
    }
    if let Some(path) = std::env::var_os("CYBO_POLICY_TRACE") {
        let lines: String = tn.iter().zip(&tt).map(|(a, b)| format!("{:.0} {:.0}\n", a * 1e9, b * 1e9)).collect();
        std::fs::write(path, lines).unwrap();
    }
    let (nm, np) = (quantile(&mut tn.clone(), 0.5), quantile(&mut tn, 0.99));
    let (tm, tp) = (quantile(&mut tt.clone(), 0.5), quantile(&mut tt, 0.99));
    let (fm, fp) = (quantile(&mut tf.clone(), 0.5), quantile(&mut tf, 0.99));
    let (wm, wp) = (quantile(&mut tw.clone(), 0.5), quantile(&mut tw, 0.99));
    println!(
        "policy step over {n} steps: native median {:.2} µs p99 {:.2} µs; tract-onnx median {:.2} µs p99 {:.2} µs",
        nm * 1e6,
        np * 1e6,
        tm * 1e6,
        tp * 1e6
    );
    // The floor is sized before the timed run; where the machine's speed
    // changed in between, its median is off tract-onnx's, and the tails
    // compare as p99 / median.
    println!(
        "host floors sized to tract-onnx's median, timed in the same loop: arithmetic median {:.2} µs p99 {:.2} µs; one read of a weights-sized buffer + arithmetic median {:.2} µs p99 {:.2} µs",
        fm * 1e6,
        fp * 1e6,
        wm * 1e6,
        wp * 1e6
    );
    println!(
        "p99 / median: native {:.2}, tract-onnx {:.2}, arithmetic floor {:.2}, weights-read floor {:.2}",
        np / nm,
        tp / tm,
        fp / fm,
        wp / wm
    );
    let dir = root().join("../../target/cybo-bench");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("policy.json"),
        format!(
            "{{\"steps\":{n},\"native_median_s\":{nm},\"native_p99_s\":{np},\"tract_median_s\":{tm},\"tract_p99_s\":{tp},\"floor_median_s\":{fm},\"floor_p99_s\":{fp},\"weights_floor_median_s\":{wm},\"weights_floor_p99_s\":{wp}}}\n"
        ),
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
