//! What a camera path adds to each frame's cost: the reprojection of the previous frame into
//! this one (`temporal::reproject`, from both depths and cameras) and the warp of the previous
//! output (`Warp::apply`), on the consecutive frames of a folder of camera paths:
//! `cargo run --release --example warp_time -- [DIR]` (default `samples/random-seq-test32`).
//! Prints the median and fastest of 9 rounds over every pair, in µs per frame, single-threaded
//! (as `denoise --sequence` and the sequence APIs run it).
use std::path::Path;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "samples/random-seq-test32".into());
    let ds = lightspeed::data::Dataset::open(Path::new(&dir))?;
    let names: Vec<String> = ds
        .views
        .iter()
        .filter_map(|v| Some(v.noisy.file_name()?.to_string_lossy().into_owned()))
        .collect();
    let geo = lightspeed::temporal::load(&ds, &names)?
        .ok_or_else(|| anyhow::anyhow!("{dir}: no camera paths"))?;
    let list: Vec<_> = geo.iter().map(|(p, f, g)| (*p, *f, g)).collect();
    let pairs = lightspeed::temporal::Pairs::new(&list, |i| names[i].clone())?;
    anyhow::ensure!(!pairs.pairs.is_empty(), "{dir}: no consecutive frames");
    let cam = &geo[0].2.camera;
    let image = vec![0.5f32; 3 * cam.w * cam.h];
    // (median, fastest) µs per frame of `f` over every pair, 9 rounds after a warm-up one
    let time = |f: &dyn Fn(usize, usize) -> f32| {
        let round = || {
            let t0 = Instant::now();
            let sum: f32 = pairs.pairs.iter().map(|(p, c, _)| f(*p, *c)).sum();
            std::hint::black_box(sum);
            t0.elapsed().as_secs_f64() * 1e6 / pairs.pairs.len() as f64
        };
        round();
        let mut us: Vec<f64> = (0..9).map(|_| round()).collect();
        us.sort_by(|a, b| a.total_cmp(b));
        (us[4], us[0])
    };
    let both = time(&|p, c| {
        let w = lightspeed::temporal::reproject(&geo[c].2, &geo[p].2);
        w.apply(&image)[0]
    });
    let warps: Vec<_> = pairs.pairs.iter().map(|(_, _, w)| w.clone()).collect();
    let index: std::collections::HashMap<usize, usize> = pairs
        .pairs
        .iter()
        .enumerate()
        .map(|(k, (_, c, _))| (*c, k))
        .collect();
    let apply = time(&|_, c| warps[index[&c]].apply(&image)[0]);
    println!(
        "{}x{} frames, {} pairs, µs per frame (median, fastest of 9 rounds): reprojection + \
         warp {:.1} ({:.1}), of which the warp of a 3-channel image {:.1} ({:.1})",
        cam.w,
        cam.h,
        pairs.pairs.len(),
        both.0,
        both.1,
        apply.0,
        apply.1
    );
    Ok(())
}
