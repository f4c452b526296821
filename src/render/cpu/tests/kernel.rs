//! The AVX2+FMA compositing kernel against the portable one: the same bits out of every
//! request on the binning stress scenes, in `f32` and `f64`. Needs a CPU with AVX2 and FMA
//! (every x86-64 CI and development machine of this project has them); elsewhere it says so and
//! checks only that the kernel is refused.

use super::Rng;
use super::binning::{run, stress_scene, upstream};
use crate::render::cpu::binning::BinningRule;
use crate::render::cpu::{CpuKernel, CpuRasterizer};

#[test]
fn avx2_kernel_changes_no_bit_of_any_output() {
    if !CpuKernel::Avx2Fma.is_supported() {
        assert!(CpuRasterizer::new().set_kernel(CpuKernel::Avx2Fma).is_err());
        eprintln!("SKIPPED avx2_kernel_changes_no_bit_of_any_output: this CPU lacks AVX2/FMA");
        return;
    }
    for seed in 1..=8u64 {
        let (map64, cam, opts) = stress_scene(seed);
        let map32 = map64.to_f32();
        let npix = cam.width() * cam.height();
        let mut rng = Rng::new(seed + 2000);
        let up32 = upstream::<f32>(&mut rng, npix);
        let up64 = upstream::<f64>(&mut rng, npix);
        for rule in [BinningRule::Footprint, BinningRule::ThreeSigma] {
            let (a, _) = run(&map32, &cam, &opts, &up32, rule, CpuKernel::Portable);
            let (b, _) = run(&map32, &cam, &opts, &up32, rule, CpuKernel::Avx2Fma);
            for (k, (x, y)) in a.iter().zip(&b).enumerate() {
                assert!(x == y, "seed {seed}, f32, {rule:?}: output {k} differs");
            }
            let (a, _) = run(&map64, &cam, &opts, &up64, rule, CpuKernel::Portable);
            let (b, _) = run(&map64, &cam, &opts, &up64, rule, CpuKernel::Avx2Fma);
            for (k, (x, y)) in a.iter().zip(&b).enumerate() {
                assert!(x == y, "seed {seed}, f64, {rule:?}: output {k} differs");
            }
        }
    }
}

#[test]
fn the_rasterizer_names_the_kernel_it_runs() {
    use crate::render::Rasterizer;
    let mut r = CpuRasterizer::new();
    r.set_kernel(CpuKernel::Portable)
        .expect("portable runs everywhere");
    assert_eq!(r.kernel(), "portable");
    if CpuKernel::Avx2Fma.is_supported() {
        r.set_kernel(CpuKernel::Avx2Fma).expect("supported");
        assert_eq!(r.kernel(), "avx2_fma");
    }
}
