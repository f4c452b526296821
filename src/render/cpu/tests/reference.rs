//! The banded, Gaussian-major, vectorisable forward against a plain per-pixel loop over the
//! list with `eval`: bit for bit, in `f32` and `f64`.

use super::parity::wide_scene;
use super::{MapF64, random_scene};
use crate::render::cpu::binning::key_index;
use crate::render::cpu::composite::{Rule, TileEntry, eval};
use crate::render::cpu::float::Float;
use crate::render::cpu::source::GaussianSource;
use crate::render::cpu::{Engine, Planes};
use crate::render::{Camera, RenderOptions, TILE_SIZE};

/// Per-pixel reference: (colour planes, depth, opacity, final T, contributors, touches).
type Reference<F> = (Vec<F>, Vec<F>, Vec<F>, Vec<F>, Vec<u32>, Vec<u32>);

fn reference<F: Float>(engine: &Engine<F>, background: [F; 3]) -> Reference<F> {
    let cam = engine.cam.expect("forward ran");
    let (w, h) = (cam.width, cam.height);
    let mut out = (
        vec![F::ZERO; 3 * w * h],
        vec![F::ZERO; w * h],
        vec![F::ZERO; w * h],
        vec![F::ZERO; w * h],
        vec![0u32; w * h],
        vec![0u32; engine.raster.len()],
    );
    let rule = Rule::<F>::new();
    let tile = TILE_SIZE as usize;
    for band in &engine.bands {
        for tx in 0..band.tiles() {
            let keys = &band.keys[band.tile_range(tx)];
            let (xb, yb) = (tx * tile, band.row * tile);
            let (xe, ye) = ((xb + tile).min(w), (yb + tile).min(h));
            for py in yb..ye {
                for px in xb..xe {
                    let (mut t, mut c, mut d, mut last) = (F::ONE, [F::ZERO; 3], F::ZERO, 0);
                    for (k, &key) in keys.iter().enumerate() {
                        let e = TileEntry::new(&engine.raster[key_index(key)]);
                        let win = e.window(xb, xe, yb, ye);
                        if !((win[0]..win[1]).contains(&px) && (win[2]..win[3]).contains(&py)) {
                            continue;
                        }
                        let pf = (F::from_f64(px as f64), F::from_f64(py as f64));
                        let Some((alpha, _)) = eval(&rule, &e, pf.0, pf.1) else {
                            continue;
                        };
                        let test_t = t * (F::ONE - alpha);
                        if test_t < rule.t_min {
                            break;
                        }
                        let wgt = alpha * t;
                        for ch in 0..3 {
                            c[ch] += e.color[ch] * wgt;
                        }
                        d += e.depth * wgt;
                        if test_t > rule.t_touch {
                            out.5[key_index(key)] += 1;
                        }
                        t = test_t;
                        last = k as u32 + 1;
                    }
                    let i = py * w + px;
                    for ch in 0..3 {
                        out.0[ch * w * h + i] = c[ch] + t * background[ch];
                    }
                    out.1[i] = d;
                    out.2[i] = F::ONE - t;
                    out.3[i] = t;
                    out.4[i] = last;
                }
            }
        }
    }
    out
}

fn check<F: Float, S: GaussianSource<F>>(src: &S, cam: &Camera, opts: &RenderOptions) {
    let n = cam.width() * cam.height();
    let (mut c, mut d, mut o) = (vec![F::ZERO; 3 * n], vec![F::ZERO; n], vec![F::ZERO; n]);
    let mut engine = Engine::<F>::default();
    engine
        .forward(
            src,
            cam,
            opts,
            Planes {
                color: &mut c,
                depth: &mut d,
                opacity: &mut o,
            },
        )
        .expect("forward");
    let r = reference(&engine, opts.background.map(F::from_f32));
    let bits = |v: &[F]| v.iter().map(|x| x.to_f64().to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&c), bits(&r.0), "colour");
    assert_eq!(bits(&d), bits(&r.1), "depth");
    assert_eq!(bits(&o), bits(&r.2), "opacity");
    assert_eq!(bits(&engine.final_t), bits(&r.3), "final transmittance");
    assert_eq!(engine.n_contrib, r.4, "contributors");
    // The pair count is the per-pixel loop's work: its contributor counts summed.
    let pairs: u64 = r.4.iter().map(|&n| u64::from(n)).sum();
    assert_eq!(engine.pairs().0, pairs, "pixel-Gaussian pairs");
    let mut touched = Vec::new();
    engine.touched_into(&mut touched);
    assert_eq!(touched, r.5, "touch counts");
}

#[test]
fn forward_matches_a_per_pixel_loop_bit_for_bit() {
    for seed in 1..=4 {
        let s = random_scene(seed);
        check::<f64, _>(&s.map, &s.cam, &s.opts);
        check::<f32, _>(&s.map.to_f32(), &s.cam, &s.opts);
    }
    let (map, cam) = wide_scene(31, 1500, 150, 100);
    let opts = RenderOptions {
        background: [0.1, 0.5, 0.9],
        ..RenderOptions::default()
    };
    check::<f32, _>(&map, &cam, &opts);
    check::<f64, _>(&MapF64::from_f32(&map), &cam, &opts);
}
