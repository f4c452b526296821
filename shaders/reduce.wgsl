// reduce.wgsl: column sums of a row-major f32 matrix (rows x cols) in a fixed order, for the
// twist partials (one row of 6 per Gaussian) and the background partials (one row of 3 per
// tile), so that only the sums are read back.
//
// Workgroup (x, y) sums column y over rows [x R, (x + 1) R), R = rows_per_group: thread t adds
// rows x R + t, + 256, ... sequentially, then a tree over the 256 threads (always the same
// pairs), and writes output[out_offset + x * cols + y], i.e. again a row-major matrix with one
// row per workgroup, which a second dispatch of the same kernel reduces to one row. The order
// depends only on the sizes, never on scheduling: results repeat bit for bit.

struct ReduceParams {
    rows: u32,
    cols: u32,
    rows_per_group: u32,
    out_offset: u32,
}

@group(0) @binding(0) var<uniform> rp: ReduceParams;
@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(2) var<storage, read_write> output: array<f32>;

var<workgroup> wg_sum: array<f32, WORKGROUP_SIZE>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
) {
    let col = wid.y;
    let first = wid.x * rp.rows_per_group;
    let end = min(first + rp.rows_per_group, rp.rows);
    var acc = 0.0;
    for (var r = first + t; r < end; r += WORKGROUP_SIZE) {
        acc += input[r * rp.cols + col];
    }
    wg_sum[t] = acc;
    for (var s = WORKGROUP_SIZE / 2u; s > 0u; s >>= 1u) {
        workgroupBarrier();
        if (t < s) {
            wg_sum[t] += wg_sum[t + s];
        }
    }
    if (t == 0u) {
        output[rp.out_offset + wid.x * rp.cols + col] = wg_sum[0];
    }
}
