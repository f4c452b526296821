//! The fuzz harnesses (`fuzz/harness`) as property tests on the stable toolchain: each target
//! meets seeded random inputs and mutations of valid ones, a few hundred per target, so the
//! harnesses never rot and the cheapest finds are made in every CI run. The real fuzzing is
//! `scripts/fuzz` (libFuzzer, minutes per target).

#[path = "../../fuzz/harness/mod.rs"]
mod harness;

/// A small deterministic generator (SplitMix64) for the inputs.
struct Inputs(u64);

impl Inputs {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }

    fn bytes(&mut self, max: usize) -> Vec<u8> {
        let n = self.below(max + 1);
        (0..n).map(|_| self.next() as u8).collect()
    }

    /// `seed` with a few bytes flipped, inserted, removed, or cut short.
    fn mutate(&mut self, seed: &[u8]) -> Vec<u8> {
        let mut b = seed.to_vec();
        for _ in 0..1 + self.below(4) {
            match self.below(4) {
                0 if !b.is_empty() => {
                    let i = self.below(b.len());
                    b[i] ^= 1 << self.below(8);
                }
                1 => {
                    let i = self.below(b.len() + 1);
                    b.insert(i, self.next() as u8);
                }
                2 if !b.is_empty() => {
                    let i = self.below(b.len());
                    b.remove(i);
                }
                _ => {
                    let n = self.below(b.len() + 1);
                    b.truncate(n);
                }
            }
        }
        b
    }
}

/// Valid inputs of the text and file targets, to mutate.
fn seeds(target: &str) -> Vec<Vec<u8>> {
    use opengs_slam::system::{CameraSection, SlamConfig};
    let text = |s: &str| s.as_bytes().to_vec();
    match target {
        "ply" => {
            let mut map = opengs_slam::gaussians::GaussianMap::new();
            for i in 0..3 {
                let g = opengs_slam::gaussians::Gaussian {
                    mean: [i as f32, 0.5, 4.0],
                    rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                    log_scale: [-2.0; 3],
                    opacity_logit: 0.5,
                    color: [0.2, 0.4, 0.6],
                };
                map.push(g, 0).unwrap();
            }
            let mut bytes = Vec::new();
            opengs_slam::gaussians::write_ply(&map, &mut bytes).unwrap();
            vec![bytes]
        }
        "config_toml" => vec![
            SlamConfig::preset("ci", CameraSection::default())
                .unwrap()
                .to_toml_string()
                .unwrap()
                .into_bytes(),
            text("[mapping]\nwindow_size = 6\n[runtime]\nseed = 3\n"),
        ],
        "intrinsics_txt" => vec![text("640 480\n500 500 319.5 239.5\n0.1 -0.05 0 0 0\n")],
        "frame_list" => vec![text("# frames\n0\n1\n2\n5\n")],
        "session_manifest" => vec![text("format = \"opengs-session\"\nversion = 1\n")],
        _ => Vec::new(),
    }
}

fn run(target: &str, inputs: usize) {
    let (_, harness) = harness::TARGETS
        .iter()
        .find(|(name, _)| *name == target)
        .unwrap_or_else(|| panic!("no target {target}"));
    let seeds = seeds(target);
    let mut g = Inputs(0x0123_4567 ^ (target.len() as u64 * 0x1000_0001));
    for i in 0..inputs {
        let input = if !seeds.is_empty() && i % 2 == 0 {
            let s = &seeds[g.below(seeds.len())];
            g.mutate(s)
        } else {
            g.bytes(600)
        };
        harness(&input);
    }
}

#[test]
fn every_fuzz_target_has_a_property_test() {
    let tested = [
        "ply",
        "config_toml",
        "c_config",
        "intrinsics_txt",
        "frame_list",
        "kitti_folder",
        "tum_folder",
        "waymo_folder",
        "push_frame",
        "ipc_header",
        "session_manifest",
        "session_files",
        "session_folder",
    ];
    let names: Vec<&str> = harness::TARGETS.iter().map(|(n, _)| *n).collect();
    assert_eq!(names, tested);
}

macro_rules! property {
    ($($name:ident: $inputs:expr),* $(,)?) => {
        $(
            #[test]
            fn $name() {
                run(stringify!($name), $inputs);
            }
        )*
    };
}

property! {
    ply: 400,
    config_toml: 400,
    c_config: 200,
    intrinsics_txt: 400,
    frame_list: 400,
    kitti_folder: 200,
    tum_folder: 200,
    waymo_folder: 200,
    push_frame: 300,
    ipc_header: 400,
    session_manifest: 30,
    session_files: 60,
    session_folder: 30,
}
