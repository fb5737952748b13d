//! A seeded mutation fuzzer over the two readers of untrusted files: EXR (with feature
//! assembly) and ONNX (import, then tract opens the model and runs one frame). A stable
//! toolchain cannot run cargo-fuzz here, so this is plain Rust: each case mutates one corpus
//! file (bit flips, byte runs, truncation, chunk copies, integers overwritten in the header)
//! with a seeded RNG, and the reader must answer with `Ok` or an error — never a panic. An
//! abort (an allocation the size checks missed) ends the process, which the test and the
//! campaign report as a failure.
//!
//! Used by `tests/data.rs` (a few hundred cases on every CI run) and by
//! `cargo run --release --example fuzz` (long campaigns; see the README).

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};

/// What a campaign found.
#[derive(Debug, Default, Clone)]
pub struct Outcome {
    pub cases: usize,
    pub ok: usize,
    pub errors: usize,
    /// (case seed, panic message) of every case that panicked.
    pub panics: Vec<(u64, String)>,
}

/// One mutation of `seed` bytes, drawn by `rng`.
pub fn mutate(seed: &[u8], rng: &mut impl Rng) -> Vec<u8> {
    let mut b = seed.to_vec();
    let rounds = rng.random_range(1..=4);
    for _ in 0..rounds {
        if b.is_empty() {
            b.push(rng.random());
            continue;
        }
        let n = b.len();
        match rng.random_range(0..6) {
            0 => {
                // a few bit flips anywhere
                for _ in 0..rng.random_range(1..=16) {
                    let i = rng.random_range(0..n);
                    b[i] ^= 1 << rng.random_range(0..8);
                }
            }
            1 => {
                // a run of random bytes
                let i = rng.random_range(0..n);
                let len = rng.random_range(1..=64).min(n - i);
                for x in &mut b[i..i + len] {
                    *x = rng.random();
                }
            }
            2 => {
                // truncation
                b.truncate(rng.random_range(0..n));
            }
            3 => {
                // a chunk copied elsewhere (length fields and offsets stop matching)
                let i = rng.random_range(0..n);
                let len = rng.random_range(1..=256).min(n - i);
                let chunk = b[i..i + len].to_vec();
                let at = rng.random_range(0..=b.len());
                b.splice(at..at, chunk);
            }
            4 | 5 => {
                // an interesting 32-bit integer in the first 2 KB, where headers, sizes and
                // offsets live
                let lim = n.min(2048).saturating_sub(4);
                if lim == 0 {
                    continue;
                }
                let i = rng.random_range(0..lim);
                let v: i32 = *[
                    0,
                    -1,
                    1,
                    i32::MAX,
                    i32::MIN,
                    65_535,
                    1 << 20,
                    99_999,
                    -99_999,
                    rng.random(),
                ]
                .get(rng.random_range(0..10))
                .unwrap_or(&0);
                b[i..i + 4].copy_from_slice(&v.to_le_bytes());
            }
            _ => unreachable!(),
        }
    }
    b
}

fn panic_text(p: Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "non-string panic".into())
}

/// Run `cases` mutations of the `corpus` files through `target`, seeded by `seed`; each case
/// gets its own seed (`seed * 1_000_003 + case`), so one failing case reruns alone. Crashing
/// inputs are written to `save` when given.
pub fn campaign(
    corpus: &[Vec<u8>],
    cases: usize,
    seed: u64,
    save: Option<&Path>,
    target: &dyn Fn(&[u8]) -> bool,
) -> Outcome {
    let mut out = Outcome::default();
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {})); // the panics are counted, not printed
    for case in 0..cases {
        let case_seed = seed.wrapping_mul(1_000_003).wrapping_add(case as u64);
        let mut rng = rand::rngs::StdRng::seed_from_u64(case_seed);
        let base = &corpus[rng.random_range(0..corpus.len())];
        let input = mutate(base, &mut rng);
        out.cases += 1;
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| target(&input))) {
            Ok(true) => out.ok += 1,
            Ok(false) => out.errors += 1,
            Err(p) => {
                if let Some(dir) = save {
                    let _ = std::fs::write(dir.join(format!("crash-{case_seed}.bin")), &input);
                }
                out.panics.push((case_seed, panic_text(p)));
            }
        }
    }
    std::panic::set_hook(hook);
    out
}

/// The EXR target: read the passes, then assemble the default features; `true` if both
/// succeed.
pub fn exr_target(bytes: &[u8]) -> bool {
    let path = PathBuf::from("<fuzz case>.exr");
    let Ok(img) = crate::data::exr::parse_passes(bytes, &path) else {
        return false;
    };
    let list: crate::data::FeatureList = "rgb,albedo,roughness,normal,depth"
        .parse()
        .expect("known features");
    crate::data::features::assemble(&img, &list, None).is_ok()
}

/// The ONNX target: import, then tract opens the model and runs one 64×64 frame; `true` if
/// all of it succeeds. fp16 files are imported and converted to fp32 first (tract runs fp16
/// convolutions at ~5 s a frame on x86).
pub fn onnx_target(bytes: &[u8]) -> bool {
    let Ok(mut m) = crate::onnx::parse(bytes.to_vec(), Path::new("<fuzz case>.onnx")) else {
        return false;
    };
    if m.meta.precision == crate::onnx::Precision::Fp16 {
        let meta = crate::onnx::Metadata {
            precision: crate::onnx::Precision::Fp32,
            ..m.meta.clone()
        };
        match crate::onnx::export(&m.folded, &meta) {
            Ok(f) => m = f,
            Err(_) => return false,
        }
    }
    let Ok(den) = crate::runtime::open(&m, crate::runtime::RuntimeKind::Tract, 1) else {
        return false;
    };
    let x = vec![0.25f32; m.meta.config.in_channels() * 64 * 64];
    den.run(&x, 1, 64, 64).is_ok()
}
