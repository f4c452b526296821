//! Throughput of the GPU radix sort (32-bit keys with u32 values) on the adapter the `gpu`
//! backend choice takes, next to a CPU stable `sort_by_key` of the same pairs in the same run.
//!
//! `cargo bench --no-default-features --features gpu --bench gpu_sort [-- SIZES...]`
//! GPU times are wall clock from submission to completion (`device.poll(Wait)`), upload
//! excluded; the first sort of each size is a warm-up (pipeline JIT on lavapipe).

use std::time::Instant;

use opengs_slam::render::gpu::{
    BackendChoice, GpuContext, GrowableBuffer, RadixSort, SelectedBackend, read_buffer,
    select_backend,
};

fn main() {
    if let Err(e) = run() {
        eprintln!("gpu_sort bench failed: {e}");
        std::process::exit(1);
    }
}

fn run() -> opengs_slam::Result<()> {
    let sizes: Vec<u32> = {
        let args: Vec<u32> = std::env::args()
            .skip(1)
            .filter_map(|a| a.replace('_', "").parse().ok())
            .collect();
        if args.is_empty() {
            vec![100_000, 1_000_000, 4_000_000]
        } else {
            args
        }
    };
    let selection = select_backend(BackendChoice::Gpu)?;
    let SelectedBackend::Gpu(adapter) = selection.backend else {
        return Err(opengs_slam::Error::Unsupported("no wgpu adapter".into()));
    };
    let ctx = GpuContext::new(&adapter)?;
    let caps = ctx.capabilities();
    println!(
        "adapter: {} ({:?}, {:?}, driver {}), subgroups {:?}",
        caps.adapter_name, caps.device_type, caps.backend, caps.driver, caps.subgroups
    );
    println!(
        "{:>9} {:>5} {:>10} {:>12} {:>10} {:>12} {:>9}",
        "pairs", "reps", "gpu ms", "gpu Mpair/s", "cpu ms", "cpu Mpair/s", "cpu/gpu"
    );
    let mut sorter = RadixSort::new(&ctx)?;
    let storage = wgpu::BufferUsages::STORAGE;
    let mut keys_buf = GrowableBuffer::new(&ctx, "bench keys", storage, 0)?;
    let mut values_buf = GrowableBuffer::new(&ctx, "bench values", storage, 0)?;
    let mut state = 0x5eed_u64;
    for &n in &sizes {
        let keys: Vec<u32> = (0..n).map(|_| splitmix(&mut state) as u32).collect();
        let values: Vec<u32> = (0..n).collect();
        let reps = (4_000_000 / n.max(1)).clamp(3, 20);
        let mut gpu_best = f64::INFINITY;
        for rep in 0..=reps {
            keys_buf.write(&ctx, &keys)?;
            values_buf.write(&ctx, &values)?;
            // Flush the uploads so the timing covers the sort only.
            ctx.queue().submit([]);
            ctx.wait(None)?;
            let start = Instant::now();
            sorter.sort_pairs(keys_buf.buffer(), values_buf.buffer(), n, 32)?;
            ctx.wait(None)?;
            let ms = start.elapsed().as_secs_f64() * 1e3;
            if rep > 0 {
                gpu_best = gpu_best.min(ms);
            }
        }
        let sorted: Vec<u32> = read_buffer(&ctx, keys_buf.buffer(), n as usize)?;
        if sorted.windows(2).any(|w| w[0] > w[1]) {
            return Err(opengs_slam::Error::InvalidState(format!(
                "GPU sort of {n} keys is not sorted"
            )));
        }
        let mut cpu_best = f64::INFINITY;
        for _ in 0..reps {
            let mut pairs: Vec<(u32, u32)> = keys.iter().copied().zip(0u32..).collect();
            let start = Instant::now();
            pairs.sort_by_key(|p| p.0);
            cpu_best = cpu_best.min(start.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box(&pairs);
        }
        let rate = |ms: f64| f64::from(n) / ms / 1e3;
        println!(
            "{n:>9} {reps:>5} {gpu_best:>10.2} {:>12.1} {cpu_best:>10.2} {:>12.1} {:>9.2}",
            rate(gpu_best),
            rate(cpu_best),
            cpu_best / gpu_best
        );
    }
    Ok(())
}

fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}
