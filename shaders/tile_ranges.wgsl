// tile_ranges.wgsl: per tile, the range [start, end) of its entries in the sorted list.
//
// After the tile sort, keys[p] is the tile id of list position p, so a tile's range starts
// where the key differs from its predecessor and ends where it differs from its successor. One
// thread per position, each writing at most its own boundaries: no atomics, no ordering. Tiles
// without entries keep the (0, 0) the host clears the buffer to before this pass.

@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> keys: array<u32>;
@group(0) @binding(2) var<storage, read_write> ranges: array<vec2<u32>>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let p = linear_workgroup(wid, nwg) * WORKGROUP_SIZE + t;
    let total = frame.size2.w;
    if (p >= total) {
        return;
    }
    let tile = keys[p];
    if (p == 0u || keys[p - 1u] != tile) {
        ranges[tile].x = p;
    }
    if (p + 1u == total || keys[p + 1u] != tile) {
        ranges[tile].y = p + 1u;
    }
}
