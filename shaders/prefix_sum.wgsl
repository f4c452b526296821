// prefix_sum.wgsl: exclusive scan of u32 (output[i] = input[0] + ... + input[i-1], wrapping),
// used by the radix sort for its histograms and by the rasterizer for tile offsets.
//
// Reduce-then-scan, one level per factor of BLOCK_SIZE (4096, or 1024 on small adapters):
//   1. `reduce`: each workgroup sums its block of input into block_sums[block];
//   2. the host scans block_sums recursively with these same two entry points, into
//      block_offsets (a level whose input fits one block runs only `scan_add`, has_offsets = 0);
//   3. `scan_add`: each workgroup scans its block locally and adds block_offsets[block].
// Every workgroup only reads what earlier dispatches wrote, so no workgroup ever waits on
// another one: no forward-progress assumption (unlike decoupled look-back), no global atomics.
//
// Inside a block, the elements are first staged in workgroup memory with coalesced loads
// (element i*256 + t by thread t); each thread then owns a contiguous run of
// ELEMENTS_PER_THREAD, sums it, and one workgroup scan over the 256 run sums gives each run its
// starting offset.

struct ScanParams {
    n: u32,
    num_blocks: u32,
    has_offsets: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: ScanParams;
@group(0) @binding(1) var<storage, read> input: array<u32>;
@group(0) @binding(2) var<storage, read_write> output: array<u32>;
@group(0) @binding(3) var<storage, read_write> block_sums: array<u32>;
@group(0) @binding(4) var<storage, read> block_offsets: array<u32>;

var<workgroup> wg_tile: array<u32, BLOCK_SIZE>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn reduce(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let block = linear_workgroup(wid, nwg);
    if (block >= params.num_blocks) {
        return;
    }
    let base = block * BLOCK_SIZE;
    var sum = 0u;
    for (var i = 0u; i < ELEMENTS_PER_THREAD; i++) {
        let index = base + i * WORKGROUP_SIZE + t;
        if (index < params.n) {
            sum += input[index];
        }
    }
    let total = workgroup_reduce(t, sum);
    if (t == 0u) {
        block_sums[block] = total;
    }
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn scan_add(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let block = linear_workgroup(wid, nwg);
    if (block >= params.num_blocks) {
        return;
    }
    let base = block * BLOCK_SIZE;
    for (var i = 0u; i < ELEMENTS_PER_THREAD; i++) {
        let index = base + i * WORKGROUP_SIZE + t;
        var value = 0u;
        if (index < params.n) {
            value = input[index];
        }
        wg_tile[i * WORKGROUP_SIZE + t] = value;
    }
    workgroupBarrier();

    let run = t * ELEMENTS_PER_THREAD;
    var run_sum = 0u;
    for (var i = 0u; i < ELEMENTS_PER_THREAD; i++) {
        run_sum += wg_tile[run + i];
    }
    var running = workgroup_inclusive_scan(t, run_sum) - run_sum;
    if (params.has_offsets != 0u) {
        running += block_offsets[block];
    }
    // Each thread rewrites only its own run, which no other thread reads any more.
    for (var i = 0u; i < ELEMENTS_PER_THREAD; i++) {
        let value = wg_tile[run + i];
        wg_tile[run + i] = running;
        running += value;
    }
    workgroupBarrier();

    for (var i = 0u; i < ELEMENTS_PER_THREAD; i++) {
        let index = base + i * WORKGROUP_SIZE + t;
        if (index < params.n) {
            output[index] = wg_tile[i * WORKGROUP_SIZE + t];
        }
    }
}
