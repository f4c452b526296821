//! The GPU foundation on the available wgpu adapter (lavapipe in CI): radix sort and prefix sum
//! against CPU references, backend selection, buffers, readback and error scopes.
//!
//! Every test holds `prereq::gpu_lock()` for its whole run (lavapipe tests are serialised) and
//! gets its device through [`context`], which skips on a machine without an adapter (fails
//! under `CI=true`).

use std::time::Instant;

use opengs_slam::Error;
use opengs_slam::render::gpu::{
    BackendChoice, BackendSelection, GpuContext, GrowableBuffer, PrefixSum, RadixSort, Readback,
    SelectedBackend, read_buffer, select_backend,
};

use crate::prereq;

/// The adapter the `gpu` backend choice takes, or a skip.
fn adapter() -> Option<wgpu::Adapter> {
    match select_backend(BackendChoice::Gpu) {
        Ok(BackendSelection {
            backend: SelectedBackend::Gpu(adapter),
            ..
        }) => Some(adapter),
        Ok(_) => prereq::missing("wgpu adapter"),
        Err(e) => prereq::missing(&format!("wgpu adapter ({e})")),
    }
}

/// A device with every limit of [`adapter`], or a skip.
fn context() -> Option<GpuContext> {
    match GpuContext::new(&adapter()?) {
        Ok(ctx) => Some(ctx),
        Err(e) => prereq::missing(&format!("wgpu adapter (device creation failed: {e})")),
    }
}

/// SplitMix64: a small seeded generator, so the tests need no extra crate.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn next_u32(&mut self) -> u32 {
        (self.next_u64() >> 32) as u32
    }

    fn below(&mut self, bound: u32) -> u32 {
        (((self.next_u64() >> 32) * u64::from(bound)) >> 32) as u32
    }
}

fn storage_buffer(ctx: &GpuContext, label: &str, data: &[u32]) -> GrowableBuffer {
    let mut buffer = GrowableBuffer::new(
        ctx,
        label,
        wgpu::BufferUsages::STORAGE,
        (data.len() * 4) as u64,
    )
    .expect("allocating a test buffer");
    buffer.write(ctx, data).expect("uploading test data");
    buffer
}

/// What a stable sort by `key & mask` gives, as (keys, values) with values = original indices.
fn cpu_stable_sort(keys: &[u32], mask: u32) -> (Vec<u32>, Vec<u32>) {
    let mut pairs: Vec<(u32, u32)> = keys.iter().copied().zip(0u32..).collect();
    pairs.sort_by_key(|&(k, _)| k & mask);
    pairs.into_iter().unzip()
}

/// Sorts `keys` (values = indices) on the GPU by their low `bits`; returns (keys, values).
fn gpu_sort(
    ctx: &GpuContext,
    sorter: &mut RadixSort,
    keys: &[u32],
    bits: u32,
) -> (Vec<u32>, Vec<u32>) {
    let indices: Vec<u32> = (0..keys.len() as u32).collect();
    let key_buffer = storage_buffer(ctx, "test keys", keys);
    let value_buffer = storage_buffer(ctx, "test values", &indices);
    sorter
        .sort_pairs(
            key_buffer.buffer(),
            value_buffer.buffer(),
            keys.len() as u32,
            bits,
        )
        .expect("GPU sort");
    let mut readback = Readback::new(ctx).expect("readback");
    let sorted_keys = readback
        .read(ctx, key_buffer.buffer(), 0, keys.len())
        .expect("reading keys");
    let sorted_values = readback
        .read(ctx, value_buffer.buffer(), 0, keys.len())
        .expect("reading values");
    (sorted_keys, sorted_values)
}

fn assert_same_as_cpu(ctx: &GpuContext, sorter: &mut RadixSort, keys: &[u32], bits: u32) {
    let mask = if bits >= 32 {
        u32::MAX
    } else {
        (1u32 << bits) - 1
    };
    let (want_keys, want_values) = cpu_stable_sort(keys, mask);
    let (got_keys, got_values) = gpu_sort(ctx, sorter, keys, bits);
    if got_values != want_values {
        let first = got_values
            .iter()
            .zip(&want_values)
            .position(|(a, b)| a != b)
            .unwrap_or(0);
        panic!(
            "n = {}, bits = {bits}: first difference at {first}: got value {} (key {:#x}), \
             want value {} (key {:#x})",
            keys.len(),
            got_values[first],
            got_keys[first],
            want_values[first],
            want_keys[first]
        );
    }
    assert_eq!(got_keys, want_keys, "n = {}, bits = {bits}", keys.len());
}

#[test]
fn radix_sort_is_stable_with_many_ties_at_awkward_sizes() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut sorter = RadixSort::new(&ctx).expect("sorter");
    let mut rng = Rng(1);
    // One sorter for every size: its scratch buffers grow and its bind groups are rebuilt.
    for n in [0, 1, 2, 255, 256, 257, 1023, 1024, 1025, 4097, 100_003, 3] {
        let keys: Vec<u32> = (0..n).map(|_| rng.below(16)).collect();
        assert_same_as_cpu(&ctx, &mut sorter, &keys, 32);
    }
}

#[test]
fn radix_sort_orders_full_range_keys() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut sorter = RadixSort::new(&ctx).expect("sorter");
    let mut rng = Rng(2);
    let keys: Vec<u32> = (0..100_003)
        .map(|i| if i % 7 == 0 { u32::MAX } else { rng.next_u32() })
        .collect();
    assert_same_as_cpu(&ctx, &mut sorter, &keys, 32);
}

#[test]
fn radix_sort_over_a_million_pairs() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut sorter = RadixSort::new(&ctx).expect("sorter");
    let mut rng = Rng(3);
    // 50k distinct keys spread over all 32 bits: every digit round does real work, with ~24 ties
    // per key.
    let keys: Vec<u32> = (0..1_200_000)
        .map(|_| rng.below(50_000).wrapping_mul(85_899))
        .collect();
    let start = Instant::now();
    assert_same_as_cpu(&ctx, &mut sorter, &keys, 32);
    eprintln!(
        "radix sort of 1.2M pairs (32 bits) on '{}' incl. upload, readback and CPU check: {:.0} ms",
        ctx.capabilities().adapter_name,
        start.elapsed().as_secs_f64() * 1e3
    );
}

#[test]
fn partial_bit_sort_orders_by_the_low_bits_only() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut sorter = RadixSort::new(&ctx).expect("sorter");
    let mut rng = Rng(4);
    // Full-range keys: the bits above `bits` must ride along without affecting the order.
    let keys: Vec<u32> = (0..100_003).map(|_| rng.next_u32()).collect();
    // 1, 3, 5 and 7 rounds end in the scratch buffers (odd), the others in place.
    for bits in [1, 4, 7, 10, 13, 16, 27] {
        assert_same_as_cpu(&ctx, &mut sorter, &keys, bits);
    }
    // bits = 0 keeps the input order.
    let (got_keys, got_values) = gpu_sort(&ctx, &mut sorter, &keys[..1000], 0);
    assert_eq!(got_keys, keys[..1000]);
    assert_eq!(got_values, (0..1000).collect::<Vec<u32>>());
}

#[test]
fn radix_sort_rejects_bad_arguments_without_panicking() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut sorter = RadixSort::new(&ctx).expect("sorter");
    let keys = storage_buffer(&ctx, "keys", &[3, 1, 2, 0]);
    let values = storage_buffer(&ctx, "values", &[0, 1, 2, 3]);
    let (k, v) = (keys.buffer(), values.buffer());
    let too_many = (k.size() / 4 + 1) as u32;
    assert!(matches!(
        sorter.sort_pairs(k, v, 4, 33),
        Err(Error::InvalidInput { .. })
    ));
    assert!(matches!(
        sorter.sort_pairs(k, k, 4, 32),
        Err(Error::InvalidInput { .. })
    ));
    assert!(matches!(
        sorter.sort_pairs(k, v, too_many, 32),
        Err(Error::SizeMismatch { .. })
    ));
    let read_only = ctx.device().create_buffer(&wgpu::BufferDescriptor {
        label: Some("no COPY_DST"),
        size: 16,
        usage: wgpu::BufferUsages::STORAGE,
        mapped_at_creation: false,
    });
    assert!(matches!(
        sorter.sort_pairs(&read_only, v, 4, 32),
        Err(Error::InvalidInput { .. })
    ));
    // The sorter still works after the rejections.
    sorter.sort_pairs(k, v, 4, 32).expect("sort");
    assert_eq!(read_buffer::<u32>(&ctx, v, 4).ok(), Some(vec![3, 1, 2, 0]));
}

fn cpu_exclusive_scan(input: &[u32]) -> Vec<u32> {
    let mut sum = 0u32;
    input
        .iter()
        .map(|&x| {
            let before = sum;
            sum = sum.wrapping_add(x);
            before
        })
        .collect()
}

#[test]
fn prefix_sum_matches_cpu_scan() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut scan = PrefixSum::new(&ctx).expect("scan");
    let mut rng = Rng(5);
    let mut output = GrowableBuffer::new(&ctx, "scan output", wgpu::BufferUsages::STORAGE, 0)
        .expect("output buffer");
    let mut readback = Readback::new(&ctx).expect("readback");
    // 1 level, exactly one block, two levels, three levels (> 1024^2), and small again.
    for n in [
        0usize, 1, 2, 1000, 1024, 1025, 100_003, 1_048_577, 1_200_000, 7,
    ] {
        let input: Vec<u32> = (0..n).map(|_| rng.below(1000)).collect();
        let input_buffer = storage_buffer(&ctx, "scan input", &input);
        output.reserve(&ctx, (n * 4) as u64).expect("output room");
        scan.exclusive_scan(input_buffer.buffer(), output.buffer(), n as u32)
            .expect("scan");
        let got: Vec<u32> = readback
            .read(&ctx, output.buffer(), 0, n)
            .expect("reading scan");
        assert_eq!(got, cpu_exclusive_scan(&input), "n = {n}");
    }
    // Sums beyond u32 wrap, as with wrapping_add.
    let input: Vec<u32> = (0..5000).map(|_| rng.next_u32()).collect();
    let input_buffer = storage_buffer(&ctx, "scan input", &input);
    scan.exclusive_scan(input_buffer.buffer(), output.buffer(), 5000)
        .expect("scan");
    let got: Vec<u32> = readback.read(&ctx, output.buffer(), 0, 5000).expect("read");
    assert_eq!(got, cpu_exclusive_scan(&input));
}

#[test]
fn sort_and_scan_run_within_webgpu_default_limits() {
    let _lock = prereq::gpu_lock();
    let Some(adapter) = adapter() else { return };
    // A device limited to 16 KiB of workgroup memory (WebGPU's guarantee) gets the small blocks
    // (4 elements per thread instead of 16), which must fit it and sort the same.
    let limits = wgpu::Limits {
        max_compute_workgroup_storage_size: 16 * 1024,
        ..adapter.limits()
    };
    let ctx = GpuContext::with_limits(&adapter, limits).expect("limited device");
    assert_eq!(ctx.capabilities().max_workgroup_storage_bytes, 16 * 1024);
    let mut sorter = RadixSort::new(&ctx).expect("sorter with small blocks");
    let mut rng = Rng(7);
    let keys: Vec<u32> = (0..100_003).map(|_| rng.below(1 << 12)).collect();
    assert_same_as_cpu(&ctx, &mut sorter, &keys, 12);
    let mut scan = PrefixSum::new(&ctx).expect("scan with small blocks");
    let input: Vec<u32> = (0..1_100_000).map(|_| rng.below(100)).collect();
    let input_buffer = storage_buffer(&ctx, "scan input", &input);
    let output = storage_buffer(&ctx, "scan output", &vec![0; input.len()]);
    scan.exclusive_scan(input_buffer.buffer(), output.buffer(), input.len() as u32)
        .expect("scan");
    let got: Vec<u32> = read_buffer(&ctx, output.buffer(), input.len()).expect("read");
    assert_eq!(got, cpu_exclusive_scan(&input));
}

#[test]
fn sort_and_scan_spill_over_the_workgroups_per_dimension_limit() {
    let _lock = prereq::gpu_lock();
    let Some(adapter) = adapter() else { return };
    // Real inputs reach 65535 workgroups per dimension only beyond the binding limit of
    // lavapipe; a device limited to 7 per dimension takes the same 2D path (x + y * x_count,
    // surplus workgroups skipped) with small inputs.
    let limits = wgpu::Limits {
        max_compute_workgroups_per_dimension: 7,
        ..adapter.limits()
    };
    let ctx = GpuContext::with_limits(&adapter, limits).expect("limited device");
    let mut sorter = RadixSort::new(&ctx).expect("sorter");
    let mut rng = Rng(8);
    // 50 blocks of 1024 or 13 of 4096: a 7 x 8 or 7 x 2 grid with surplus.
    let n = 50 * 1024 - 5;
    let keys: Vec<u32> = (0..n).map(|_| rng.below(1 << 20)).collect();
    assert_same_as_cpu(&ctx, &mut sorter, &keys, 20);
    let mut scan = PrefixSum::new(&ctx).expect("scan");
    let input: Vec<u32> = (0..n).map(|_| rng.below(100)).collect();
    let input_buffer = storage_buffer(&ctx, "scan input", &input);
    let output = storage_buffer(&ctx, "scan output", &vec![0; input.len()]);
    scan.exclusive_scan(input_buffer.buffer(), output.buffer(), input.len() as u32)
        .expect("scan");
    let got: Vec<u32> = read_buffer(&ctx, output.buffer(), input.len()).expect("read");
    assert_eq!(got, cpu_exclusive_scan(&input));
}

#[test]
#[ignore = "GL llvmpipe needs over 15 min to compile these shaders with a cold Mesa cache \
            (Vulkan lavapipe: about 1 s); run with --ignored"]
fn sort_runs_on_an_adapter_without_subgroups() {
    let _lock = prereq::gpu_lock();
    // The GL backend (llvmpipe here) has no subgroup operations; the kernels do not need them.
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::GL));
    let Some(adapter) = adapters.first() else {
        eprintln!("SKIP: no GL adapter to run the sort without subgroups");
        return;
    };
    let ctx = GpuContext::new(adapter).expect("GL device");
    assert_eq!(ctx.capabilities().subgroups, None);
    let mut sorter = RadixSort::new(&ctx).expect("sorter on GL");
    let mut rng = Rng(6);
    let keys: Vec<u32> = (0..20_011).map(|_| rng.below(300)).collect();
    assert_same_as_cpu(&ctx, &mut sorter, &keys, 9);
}

/// Whether the machine has an adapter `auto` would take, by wgpu's own enumeration.
fn real_gpu_present() -> bool {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all());
    pollster::block_on(instance.enumerate_adapters(backends))
        .iter()
        .any(|a| {
            matches!(
                a.get_info().device_type,
                wgpu::DeviceType::DiscreteGpu
                    | wgpu::DeviceType::IntegratedGpu
                    | wgpu::DeviceType::VirtualGpu
            )
        })
}

#[test]
fn forced_gpu_backend_takes_any_adapter_lavapipe_here() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let caps = ctx.capabilities();
    eprintln!("forced GPU backend: {caps:?}");
    if real_gpu_present() {
        assert_ne!(
            caps.device_type,
            wgpu::DeviceType::Cpu,
            "a real GPU ranks first"
        );
    } else {
        // This machine: lavapipe, a Vulkan device of type Cpu, wins over GL llvmpipe.
        assert_eq!(caps.device_type, wgpu::DeviceType::Cpu);
        assert_eq!(caps.backend, wgpu::Backend::Vulkan);
        let subgroups = caps.subgroups.expect("lavapipe has subgroups");
        assert!(subgroups.min >= 1 && subgroups.min <= subgroups.max);
        assert!(caps.max_storage_buffer_binding_size >= 1 << 27);
    }
}

#[test]
fn auto_backend_takes_the_cpu_rasterizer_without_a_real_gpu() {
    let _lock = prereq::gpu_lock();
    let selection = select_backend(BackendChoice::Auto).expect("auto never fails");
    eprintln!("auto backend: {}", selection.reason);
    match (&selection.backend, real_gpu_present()) {
        (SelectedBackend::Cpu, false) => {
            assert!(
                selection.reason.starts_with("no real GPU"),
                "{}",
                selection.reason
            );
        }
        (SelectedBackend::Gpu(adapter), true) => {
            assert_ne!(adapter.get_info().device_type, wgpu::DeviceType::Cpu);
            assert!(
                selection.reason.starts_with("real GPU"),
                "{}",
                selection.reason
            );
        }
        (backend, real) => panic!("auto chose {backend:?} with real GPU present = {real}"),
    }
    let cpu = select_backend(BackendChoice::Cpu).expect("cpu never fails");
    assert!(matches!(cpu.backend, SelectedBackend::Cpu));
}

#[test]
fn wgpu_validation_errors_become_gpu_errors() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let small =
        GrowableBuffer::new(&ctx, "small", wgpu::BufferUsages::STORAGE, 256).expect("buffer");
    let result = ctx.scoped("deliberately copying past the end", || {
        let mut encoder = ctx
            .device()
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        encoder.copy_buffer_to_buffer(small.buffer(), 0, small.buffer(), 128, 1024);
        ctx.queue().submit([encoder.finish()]);
        Ok(())
    });
    match result {
        Err(Error::Gpu(message)) => assert!(message.contains("deliberately"), "{message}"),
        other => panic!("expected Error::Gpu, got {other:?}"),
    }
    // The device is still usable and nothing leaked to the uncaptured handler.
    assert_eq!(ctx.take_uncaptured_error(), None);
    let data = [1u32, 2, 3, 4];
    let mut buffer = storage_buffer(&ctx, "after", &data);
    assert_eq!(
        read_buffer::<u32>(&ctx, buffer.buffer(), 4).ok(),
        Some(data.to_vec())
    );
    // Growing beyond the binding limit fails clearly.
    let limit = buffer.limit();
    assert!(matches!(
        buffer.reserve(&ctx, limit + 4),
        Err(Error::BudgetExceeded { .. })
    ));
}

#[test]
fn growable_buffer_keeps_its_contents_and_its_allocation() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let data: Vec<u32> = (0..1000).map(|i| i * 3 + 1).collect();
    let mut buffer = storage_buffer(&ctx, "grow", &data);
    let generation = buffer.generation();
    // Within the capacity: no reallocation.
    assert!(!buffer.reserve(&ctx, 4000).expect("reserve"));
    assert_eq!(buffer.generation(), generation);
    // Growing with preservation keeps the first 4000 bytes.
    assert!(buffer.reserve_preserving(&ctx, 40_000, 4000).expect("grow"));
    assert!(buffer.capacity() >= 40_000);
    assert_eq!(buffer.generation(), generation + 1);
    let mut readback = Readback::new(&ctx).expect("readback");
    let mut got = vec![0u32; 1000];
    readback
        .read_into(&ctx, buffer.buffer(), 0, &mut got)
        .expect("read");
    assert_eq!(got, data);
    // An offset read, and a read past the end is an error, not a panic.
    let tail: Vec<u32> = readback.read(&ctx, buffer.buffer(), 3996, 1).expect("read");
    assert_eq!(tail, vec![data[999]]);
    let capacity = buffer.capacity();
    assert!(matches!(
        readback.read::<u32>(&ctx, buffer.buffer(), capacity - 4, 2),
        Err(Error::SizeMismatch { .. })
    ));
}
