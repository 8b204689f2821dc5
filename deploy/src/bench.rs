//! `bevpilot bench llm` and `bevpilot bench kernels`.

use std::time::Instant;

use bevpilot_core::stats::quantile;
use burn::tensor::Device;
use rand::{Rng, SeedableRng};
use sft_lora::sftdata::SftRecord;

use crate::engine::kernels::{matmul_int4, matmul_kmajor, Activations, F32Matrix, Int4Matrix, Isa};
use crate::engine::Engine;
use crate::error::Result;

/// One row of a benchmark table.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub what: String,
    pub value: f64,
    pub unit: &'static str,
}

fn row(what: impl Into<String>, value: f64, unit: &'static str) -> Row {
    Row {
        what: what.into(),
        value,
        unit,
    }
}

/// Single-frame latency of the detector engine against burn's forward on
/// one thread (how the agent runs it) and the engine on every core.
pub fn detector(det: &train_bev::Detector, iters: usize) -> Result<Vec<Row>> {
    let img = train_bev::bench::frame(det);
    let engine = crate::detector::DetectorEngine::new(det)?;
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| crate::Error::Invalid(format!("a one-thread pool: {e}")))?;
    let size = format!("{}x{}", img.width(), img.height());
    let isa = Isa::detect().name();
    let timed = [
        (
            "flex, 1 thread".to_string(),
            one.install(|| train_bev::bench::latency(|| drop(det.detect(&img)), iters)),
        ),
        (
            format!("engine {isa}, 1 thread"),
            one.install(|| train_bev::bench::latency(|| drop(engine.detect(&img)), iters)),
        ),
        (
            format!("engine {isa}, every core"),
            train_bev::bench::latency(|| drop(engine.detect(&img)), iters),
        ),
    ];
    let mut rows = Vec::new();
    for (what, (p50, p99)) in timed {
        rows.push(row(format!("detector latency p50, 1 frame {size} ({what})"), p50, "ms"));
        rows.push(row(format!("detector latency p99, 1 frame {size} ({what})"), p99, "ms"));
    }
    Ok(rows)
}

/// Decision latency of burn's FP32 model, the engine over FP32 weights and
/// the engine over the GPTQ Int4 weights (f32 and int8 inputs), on the first
/// `n` validation prompts.
pub fn llm(fp32_dir: &std::path::Path, gptq_dir: &std::path::Path, val: &[SftRecord], n: usize) -> Result<Vec<Row>> {
    let recs = &val[..n.min(val.len())];
    let device = Device::flex();
    let (_, burn_model, tk) = sft_lora::stage::load_model(fp32_dir, &device)?;
    let prompts: Vec<Vec<u32>> = recs
        .iter()
        .map(|r| sft_lora::chat::prompt_ids(&tk, &r.messages[0].content, &r.messages[1].content))
        .collect::<Result<_, _>>()?;
    let grammar = sft_lora::grammar::Grammar::new(&tk)?;
    let mut rows = Vec::new();
    let mut latencies = Vec::new();
    let mut burn_answers = Vec::new();
    for p in &prompts {
        let (a, s) = sft_lora::eval::decide(&burn_model, &grammar, p, &device);
        latencies.push(s * 1e3);
        burn_answers.push(a);
    }
    let burn_p50 = quantile(&latencies, 0.5);
    rows.push(row("burn FP32: decision latency p50", burn_p50, "ms"));
    rows.push(row("burn FP32: decision latency p99", quantile(&latencies, 0.99), "ms"));
    let fp_bytes = 4.0 * burn::module::Module::num_params(&burn_model) as f64;
    drop(burn_model);
    let names = ["engine FP32", "engine Int4", "engine W4A8"];
    let engines = [
        Engine::load_with(fp32_dir, Activations::F32)?,
        Engine::load_with(gptq_dir, Activations::F32)?,
        Engine::load_with(gptq_dir, Activations::Int8)?,
    ];
    // Every prompt through each engine in turn, so that the machine's
    // drift during the run touches all three alike.
    let mut prefill_s = [0.0f64; 3];
    let mut prefill_tokens = 0;
    for p in prompts.iter().take(20) {
        prefill_tokens += p.len();
        for (e, s) in engines.iter().zip(&mut prefill_s) {
            // Without the prefix cache: a tokens/s figure of the whole prompt.
            let (mut kv, t0) = (e.new_cache(), Instant::now());
            e.forward(p, &mut kv);
            *s += t0.elapsed().as_secs_f64();
        }
    }
    let mut lat = vec![Vec::new(); 3];
    let mut decode = [(0usize, 0.0f64); 3];
    let mut answers = vec![Vec::new(); 3];
    for p in &prompts {
        for (i, e) in engines.iter().enumerate() {
            let (a, t) = e.decide(p);
            lat[i].push(t.total_s() * 1e3);
            decode[i].0 += t.decode_tokens;
            decode[i].1 += t.decode_s;
            answers[i].push(a);
        }
    }
    let engine_p50: Vec<f64> = lat.iter().map(|l| quantile(l, 0.5)).collect();
    // Answer tokens against forward passes after the prefill: the forced
    // tail of each answer is never fed.
    let answer_tokens: usize = answers[2].iter().map(Vec::len).sum();
    rows.push(row(
        "engine W4A8: answer tokens per decision",
        answer_tokens as f64 / prompts.len() as f64,
        "",
    ));
    rows.push(row(
        "engine W4A8: decode passes per decision",
        decode[2].0 as f64 / prompts.len() as f64,
        "",
    ));
    for (i, name) in names.iter().enumerate() {
        let same = answers[i].iter().zip(&burn_answers).filter(|(a, b)| a == b).count();
        rows.push(row(
            format!("{name}: prefill (whole prompt)"),
            prefill_tokens as f64 / prefill_s[i].max(1e-9),
            "tokens/s",
        ));
        rows.push(row(
            format!("{name}: decode"),
            decode[i].0 as f64 / decode[i].1.max(1e-9),
            "tokens/s",
        ));
        rows.push(row(
            format!("{name}: decision latency p50 (prefix cache)"),
            engine_p50[i],
            "ms",
        ));
        rows.push(row(
            format!("{name}: decision latency p99 (prefix cache)"),
            quantile(&lat[i], 0.99),
            "ms",
        ));
        rows.push(row(
            format!("{name}: linear weights in memory"),
            engines[i].linear_bytes() as f64 / 1e6,
            "MB",
        ));
        rows.push(row(
            format!("{name}: answers identical to burn FP32"),
            100.0 * same as f64 / prompts.len() as f64,
            "%",
        ));
    }
    // Parity of the Int4 engine (its answers above) with burn running the
    // same dequantized weights.
    let deq = quantize_gptq::checkpoint::load(gptq_dir, &device)?.model;
    let engine = &engines[1];
    let (mut same, mut max_diff) = (0, 0.0f32);
    for (i, (p, a)) in prompts.iter().zip(&answers[1]).enumerate() {
        let (b, _) = sft_lora::eval::decide(&deq, &grammar, p, &device);
        same += (*a == b) as usize;
        if i < 20 {
            let mut kv = engine.new_cache();
            let ours = engine.forward(p, &mut kv);
            let ids: Vec<i64> = p.iter().map(|&t| t as i64).collect();
            let t = burn::tensor::Tensor::<2, burn::tensor::Int>::from_data(
                burn::tensor::TensorData::new(ids, [1, p.len()]),
                &device,
            );
            let logits = deq.forward(t, None);
            let [_, n, v] = logits.dims();
            let theirs = logits
                .narrow(1, n - 1, 1)
                .reshape([v])
                .into_data()
                .try_to_vec::<f32>()
                .expect("f32");
            max_diff = ours
                .iter()
                .zip(&theirs)
                .map(|(a, b)| (a - b).abs())
                .fold(max_diff, f32::max);
        }
    }
    rows.push(row(
        "engine Int4: answers identical to burn on the dequantized weights",
        100.0 * same as f64 / prompts.len() as f64,
        "%",
    ));
    rows.push(row(
        "engine Int4: max |logit - burn dequantized| (20 prompts), x 1e-6",
        1e6 * max_diff as f64,
        "",
    ));
    rows.push(row("burn FP32: all weights", fp_bytes / 1e6, "MB"));
    let w4a8_same = answers[2].iter().zip(&answers[1]).filter(|(a, b)| a == b).count();
    rows.push(row(
        "engine W4A8: answers identical to engine Int4",
        100.0 * w4a8_same as f64 / prompts.len() as f64,
        "%",
    ));
    for (i, name) in [(1, "Int4"), (2, "W4A8")] {
        rows.push(row(
            format!("speed-up of engine {name} over burn FP32 (p50)"),
            burn_p50 / engine_p50[i],
            "x",
        ));
        rows.push(row(
            format!("speed-up of engine {name} over engine FP32 (p50)"),
            engine_p50[0] / engine_p50[i],
            "x",
        ));
    }
    rows.push(row(
        "peak RSS of the process",
        bevpilot_core::memory::peak_rss() / 1e6,
        "MB",
    ));
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    rows.extend(kernel_table(Isa::detect(), threads, 0.2, &[1024], &[1])?);
    Ok(rows)
}

/// This machine's measured FP32 peak [GFLOP/s]: every core runs
/// independent chains of fused multiply-adds on the widest vectors it has,
/// for `secs` seconds; flops counted / wall time. With the lanes and the
/// thread count in the description.
pub fn fp32_peak_gflops(secs: f64) -> (f64, String) {
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let (lanes, name) = fma_lanes();
    let per_call = fma_flops_per_call(lanes);
    let pool = match rayon::ThreadPoolBuilder::new().num_threads(threads).build() {
        Ok(p) => p,
        Err(_) => return (0.0, "no thread pool".into()),
    };
    // Each thread repeats calls until the time is up; the slowest sets the wall time.
    let calls: Vec<(u64, f64)> = pool.broadcast(|_| {
        let t0 = Instant::now();
        let mut n = 0u64;
        while t0.elapsed().as_secs_f64() < secs {
            std::hint::black_box(fma_chains(lanes));
            n += 1;
        }
        (n, t0.elapsed().as_secs_f64())
    });
    let wall = calls.iter().map(|c| c.1).fold(0.0, f64::max);
    let flops: f64 = calls.iter().map(|c| c.0 as f64 * per_call).sum();
    (
        flops / wall / 1e9,
        format!("measured: {threads} threads of {name} FMA chains"),
    )
}

/// FMA iterations per call of [`fma_chains`], and independent chains.
const FMA_ITERS: usize = 100_000;
const FMA_CHAINS: usize = 12;

fn fma_flops_per_call(lanes: usize) -> f64 {
    (FMA_ITERS * FMA_CHAINS * lanes * 2) as f64
}

/// The widest FMA vectors this CPU has: (f32 lanes, name).
fn fma_lanes() -> (usize, &'static str) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return (16, "AVX-512");
        }
        if std::arch::is_x86_feature_detected!("fma") && std::arch::is_x86_feature_detected!("avx2") {
            return (8, "AVX2");
        }
    }
    (1, "scalar")
}

/// Runs the FMA chains of width `lanes`; returns a value that depends on them all.
fn fma_chains(lanes: usize) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: the widths dispatch on the features fma_lanes detected.
        if lanes == 16 {
            return unsafe { fma_avx512() };
        }
        if lanes == 8 {
            return unsafe { fma_avx2() };
        }
    }
    let mut acc = [1.0f32; FMA_CHAINS];
    for _ in 0..FMA_ITERS {
        for a in &mut acc {
            *a = a.mul_add(0.999_999, 1e-7);
        }
    }
    acc.iter().sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_avx512() -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    let mut acc = [_mm512_set1_ps(1.0); FMA_CHAINS];
    for _ in 0..FMA_ITERS {
        for x in &mut acc {
            *x = _mm512_fmadd_ps(*x, a, b);
        }
    }
    acc.iter().map(|&x| _mm512_reduce_add_ps(x)).sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_avx2() -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    let mut acc = [_mm256_set1_ps(1.0); FMA_CHAINS];
    for _ in 0..FMA_ITERS {
        for x in &mut acc {
            *x = _mm256_fmadd_ps(*x, a, b);
        }
    }
    let mut out = [0.0f32; 8];
    let mut sum = 0.0;
    for x in acc {
        _mm256_storeu_ps(out.as_mut_ptr(), x);
        sum += out.iter().sum::<f32>();
    }
    sum
}

fn time_per_call(secs: f64, mut f: impl FnMut()) -> f64 {
    let (mut iters, t0) = (0usize, Instant::now());
    while t0.elapsed().as_secs_f64() < secs || iters < 3 {
        f();
        iters += 1;
    }
    t0.elapsed().as_secs_f64() / iters as f64
}

/// GFLOP/s (2 M K N / t) of the Int4 g128 kernels (f32 and int8 inputs) and
/// of the f32 kernel at M in {1, 16, 128}, K = N in {512, 1024, 2048}, on
/// `threads` threads with the kernels of `isa`.
pub fn kernels(isa: Isa, threads: usize, secs: f64) -> Result<Vec<Row>> {
    kernel_table(isa, threads, secs, &[512, 1024, 2048], &[1, 16, 128])
}

/// The kernel rows for each K = N in `kns` and M in `ms`, and the FP32 peak.
pub fn kernel_table(isa: Isa, threads: usize, secs: f64, kns: &[usize], ms: &[usize]) -> Result<Vec<Row>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| crate::error::Error::Invalid(format!("cannot start {threads} benchmark threads: {e}")))?;
    let threads = pool.current_num_threads(); // 0 asks for one per core
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut rows = Vec::new();
    for &kn in kns {
        let groups = kn / 128;
        let codes: Vec<u32> = (0..kn * kn).map(|_| rng.random_range(0..16)).collect();
        let scale: Vec<f32> = (0..kn * groups).map(|_| rng.random_range(0.01..0.1)).collect();
        let zero: Vec<f32> = vec![8.0; kn * groups];
        let g_idx: Vec<u32> = (0..kn).map(|c| (c / 128) as u32).collect();
        let w = Int4Matrix::new(kn, kn, &codes, &scale, &zero, &g_idx);
        let dense: Vec<f32> = (0..kn).flat_map(|r| w.dequantize_row(r)).collect();
        let f = F32Matrix::new(kn, kn, &dense);
        for &m in ms {
            let x: Vec<f32> = (0..m * kn).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut y = vec![0.0; m * kn];
            let flops = 2.0 * (m * kn * kn) as f64;
            for (what, act) in [
                ("x f32 ", Some(Activations::F32)),
                ("x int8", Some(Activations::Int8)),
                ("f32 weights", None),
            ] {
                let t = pool.install(|| {
                    time_per_call(secs, || match act {
                        Some(act) => matmul_int4(isa, act, &w, &x, m, &mut y),
                        None => matmul_kmajor(isa, &f.wt, kn, kn, &x, m, &mut y),
                    })
                });
                let name = match act {
                    Some(_) => format!("Int4 g128 {what}"),
                    None => what.to_string(),
                };
                rows.push(row(
                    format!("{name}, M {m} x K {kn} x N {kn}, {threads} threads ({})", isa.name()),
                    flops / t / 1e9,
                    "GFLOP/s",
                ));
                if m == 1 {
                    let bytes = if act.is_some() { w.bytes() } else { 4 * f.wt.len() };
                    rows.push(row(
                        format!("  weight bytes read per second at M 1, K = N {kn}"),
                        bytes as f64 / t / 1e9,
                        "GB/s",
                    ));
                }
            }
        }
    }
    // The elementwise kernels at the quick models' widths: a softmax over
    // 120 keys (the detector's encoder) and SiLU x up over the LM's 384
    // hidden units of one token.
    let mut scores: Vec<f32> = (0..120).map(|_| rng.random_range(-8.0..8.0)).collect();
    let t = time_per_call(secs, || {
        crate::engine::kernels::softmax(isa, &mut scores);
        scores.iter_mut().for_each(|x| *x = 8.0 * *x - 1.0);
    });
    rows.push(row(
        format!("softmax of 120 values ({})", isa.name()),
        120.0 / t / 1e6,
        "M values/s",
    ));
    let (g, u): (Vec<f32>, Vec<f32>) = (0..384)
        .map(|_| (rng.random_range(-6.0..6.0), rng.random_range(-1.0..1.0)))
        .unzip();
    let mut out = vec![0.0f32; 384];
    let t = time_per_call(secs, || crate::engine::kernels::silu_mul(isa, &g, &u, &mut out));
    rows.push(row(
        format!("SiLU(g) x u of 384 values ({})", isa.name()),
        384.0 / t / 1e6,
        "M values/s",
    ));
    let (peak, how) = fp32_peak_gflops(secs.max(0.2));
    rows.push(row(format!("FP32 peak of this machine ({how})"), peak, "GFLOP/s"));
    Ok(rows)
}
