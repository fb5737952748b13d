//! Dataset reading: both Blender EXR layouts, feature values, sanitising, manifest integrity and
//! bad-input handling.

mod common;

use std::collections::BTreeMap;

use common::*;
use lightspeed::data::dataset::load_view;
use lightspeed::data::{read_passes, DataError, Dataset, FeatureList, Split};

#[test]
fn reads_blender5_multipart_sample() {
    let ds = Dataset::open(&sample_dir()).unwrap();
    assert_eq!(ds.views.len(), 48);
    let v = &ds.views[0];
    let img = read_passes(&v.noisy).unwrap();
    assert_eq!((img.width, img.height), (64, 64));
    assert_eq!(img.view_layer, "ViewLayer");
    for pass in [
        "Combined",
        "Depth",
        "Normal",
        "Diffuse Color",
        "Glossy Color",
        "Glossy Direct",
        "Glossy Indirect",
        "Denoising Albedo",
        "Denoising Normal",
        "Roughness",
    ] {
        assert!(
            img.passes.contains_key(pass),
            "sample lacks {pass}: {:?}",
            img.pass_names()
        );
    }
    let r = read_passes(v.reference.as_ref().unwrap()).unwrap();
    assert!(r.passes.contains_key("Combined"));
    assert!(
        !r.passes.contains_key("Normal"),
        "the reference holds Combined, not the passes"
    );
    // Normals of geometry are unit length; background pixels are 0.
    let n = img.color3("Normal").unwrap();
    let mut unit = 0;
    for ((x, y), z) in n[0].iter().zip(n[1]).zip(n[2]) {
        let len = (x * x + y * y + z * z).sqrt();
        assert!(len < 1.01, "normal longer than 1: {len}");
        unit += usize::from((len - 1.0).abs() < 0.01);
    }
    assert!(unit > 1000, "too few unit normals: {unit}");
    // Every feature loads, with the expected channel counts.
    let all: FeatureList = "rgb,albedo,roughness,roughness_aov,normal,relnormal,depth"
        .parse()
        .unwrap();
    let s = load_view(v, &all, true, Some((64, 64))).unwrap();
    assert_eq!(s.input.len(), 17 * 64 * 64);
    assert_eq!(s.target.as_ref().unwrap().len(), 3 * 64 * 64);
    // The 512-spp reference is far smoother than the 1-spp input: its pixel-to-pixel
    // differences are smaller.
    let tv = |x: &[f32]| {
        x.windows(2)
            .map(|w| (w[1] - w[0]).abs().min(1.0) as f64)
            .sum::<f64>()
    };
    assert!(tv(&s.target.unwrap()[..4096]) < tv(&s.input[..4096]));
}

#[test]
fn reads_blender4_single_part_and_multipart_alike() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (4, 2);
    let passes = blender4_passes(w * h, 0.75);
    let p4 = dir.path().join("b4.exr");
    write_blender_exr(&p4, w, h, Layout::SinglePart, "RenderLayer", &passes);
    let p5 = dir.path().join("b5.exr");
    write_blender_exr(&p5, w, h, Layout::MultiPart, "RenderLayer", &passes);
    let a = read_passes(&p4).unwrap();
    let b = read_passes(&p5).unwrap();
    assert_eq!(a.view_layer, "RenderLayer");
    // Blender 4 names are read as Blender 5 names.
    assert_eq!(
        a.pass_names(),
        vec![
            "Combined",
            "Depth",
            "Diffuse Color",
            "Glossy Color",
            "Glossy Direct",
            "Glossy Indirect",
            "Normal"
        ]
    );
    assert_eq!(a.pass_names(), b.pass_names());
    let f = FeatureList::default();
    let (fa, _) = lightspeed::data::features::assemble(&a, &f, None).unwrap();
    let (fb, _) = lightspeed::data::features::assemble(&b, &f, None).unwrap();
    assert_eq!(fa, fb);
    assert_eq!(fa.len(), 12 * w * h);
    let n = w * h;
    assert!(fa[..3 * n].iter().all(|&v| v == 0.75)); // rgb
    assert!(fa[3 * n..6 * n].iter().all(|&v| v == 0.75)); // albedo = 0.5 + 0.25
    assert!(fa[6 * n..9 * n].iter().all(|&v| v == 0.5)); // roughness = 1 / (1 + 0.5 + 0.5)
    assert!(fa[9 * n..11 * n].iter().all(|&v| v == 0.0) && fa[11 * n..].iter().all(|&v| v == 1.0));
}

#[test]
fn feature_values_on_a_hand_made_image() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (3, 1);
    let px = |v: [f32; 3]| v.to_vec();
    let passes: Vec<PassData> = vec![
        // pixel 0 normal, pixel 1 NaN, pixel 2 a firefly
        (
            "Combined",
            vec![
                ("R", px([0.5, f32::NAN, 1.0e5])),
                ("G", px([0.25, 0.0, 1.0])),
                ("B", px([0.0, -1.0, 2.0])),
            ],
        ),
        (
            "Diffuse Color",
            vec![
                ("R", px([0.2, 0.0, 1.0])),
                ("G", px([0.3, 0.0, 0.0])),
                ("B", px([0.4, 0.0, 0.0])),
            ],
        ),
        (
            "Glossy Color",
            vec![
                ("R", px([0.1, 0.0, 0.0])),
                ("G", px([0.1, 0.0, 0.0])),
                ("B", px([0.1, 0.0, 0.0])),
            ],
        ),
        (
            "Glossy Direct",
            vec![
                ("R", px([3.0, 0.0, 0.0])),
                ("G", px([0.0, 0.0, 0.0])),
                ("B", px([1.0, 0.0, 0.0])),
            ],
        ),
        (
            "Glossy Indirect",
            vec![
                ("R", px([1.0, 0.0, 0.0])),
                ("G", px([0.0, 0.0, 0.0])),
                ("B", px([0.0, 0.0, 0.0])),
            ],
        ),
        (
            "Normal",
            vec![
                ("X", px([1.0, 0.0, 0.0])),
                ("Y", px([0.0, 1.0, 0.0])),
                ("Z", px([0.0, 0.0, 1.0])),
            ],
        ),
        ("Depth", vec![("Z", px([0.0, 3.0, 1.0e10]))]),
        ("Roughness", vec![("X", px([0.25, 2.0, 0.0]))]),
    ];
    let p = dir.path().join("hand.exr");
    write_blender_exr(&p, w, h, Layout::MultiPart, "ViewLayer", &passes);
    let img = read_passes(&p).unwrap();
    // A camera turned 90° about Z: camera right = world +Y, up = world +Z, back = world +X
    // (the columns of the camera-to-world matrix).
    let cam = [
        [0.0, 0.0, 1.0, 5.0],
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 1.5],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let f: FeatureList = "rgb,albedo,roughness,roughness_aov,relnormal,depth"
        .parse()
        .unwrap();
    let (v, st) = lightspeed::data::features::assemble(&img, &f, Some(&cam)).unwrap();
    let ch = |c: usize| &v[c * 3..c * 3 + 3];
    // rgb: NaN -> 0, negative -> 0, firefly 1e5 -> 256 (f16 stores 1e5 as +inf: also 256)
    assert_eq!(ch(0), &[0.5, 0.0, 256.0]);
    assert_eq!(ch(1), &[0.25, 0.0, 1.0]);
    assert_eq!(ch(2), &[0.0, 0.0, 2.0]);
    // albedo = diffuse + glossy colour (f16 precision)
    assert!(
        (ch(3)[0] - 0.3).abs() < 1e-3
            && (ch(4)[0] - 0.4).abs() < 1e-3
            && (ch(5)[0] - 0.5).abs() < 1e-3
    );
    // roughness = 1 / (1 + direct + indirect): R 1/(1+4), G 1, B 1/(1+1)
    assert_eq!(ch(6)[0], 0.2);
    assert_eq!(ch(7)[0], 1.0);
    assert_eq!(ch(8)[0], 0.5);
    // roughness AOV clamped to [0, 1]
    assert_eq!(ch(9), &[0.25, 1.0, 0.0]);
    // camera-space normals: world +X (pixel 0) is the camera's back axis (z), world +Y its
    // right axis (x), world +Z its up axis (y)
    assert_eq!([ch(10)[0], ch(11)[0], ch(12)[0]], [0.0, 0.0, 1.0]);
    assert_eq!([ch(10)[1], ch(11)[1], ch(12)[1]], [1.0, 0.0, 0.0]);
    assert_eq!([ch(10)[2], ch(11)[2], ch(12)[2]], [0.0, 1.0, 0.0]);
    // depth = 1 / (1 + z); Blender's background (1e10, +inf in f16) -> 0
    assert_eq!(ch(13)[0], 1.0);
    assert_eq!(ch(13)[1], 0.25);
    assert!(ch(13)[2] < 1e-9);
    // counted: NaN + the f16-infinite firefly (2 non-finite) + 1 inf depth, one negative, one
    // clamped AOV value
    assert_eq!((st.nonfinite, st.negative, st.clamped), (3, 1, 1), "{st:?}");
}

#[test]
fn clean_aux_layer_is_read_beside_the_1spp_layer_and_never_as_the_colour() {
    use lightspeed::data::features::assemble;
    use lightspeed::data::AuxSource;
    let dir = tempfile::tempdir().unwrap();
    let main = blender4_passes(4, 0.5);
    // the clean layer's Combined (Blender writes one for every layer) must never be the colour
    let clean = blender4_passes(4, 9.0)
        .into_iter()
        .map(|(name, chans)| {
            let v = if name == "Combined" { 9.0 } else { 0.125 };
            let chans = chans
                .into_iter()
                .map(|(l, px)| (l, vec![if l == "A" { 1.0 } else { v }; px.len()]))
                .collect();
            (name, chans)
        })
        .collect::<Vec<_>>();
    for layout in [Layout::MultiPart, Layout::SinglePart] {
        let p = dir.path().join("two.exr");
        // "CleanAux" sorts before "ViewLayer": the reader must not take it for the main layer
        write_blender_exr_layers(
            &p,
            2,
            2,
            layout,
            &[("CleanAux", &clean), ("ViewLayer", &main)],
        );
        let img = read_passes(&p).unwrap();
        assert_eq!(img.view_layer, "ViewLayer");
        assert!(img.clean_aux.is_some());
        let noisy: FeatureList = "rgb,albedo".parse().unwrap();
        let clean_list: FeatureList = "rgb,albedo,aux=clean".parse().unwrap();
        assert_eq!(clean_list.1, AuxSource::Clean);
        assert_eq!(clean_list.to_string(), "rgb,albedo,aux=clean");
        assert_eq!(noisy.with_aux(AuxSource::Clean), clean_list);
        let (a, _) = assemble(&img, &noisy, None).unwrap();
        let (b, _) = assemble(&img, &clean_list, None).unwrap();
        // rgb from the 1-spp layer in both; albedo = diffuse + glossy colour of the chosen layer
        assert!(
            a[..12].iter().chain(&b[..12]).all(|&v| v == 0.5),
            "{a:?} {b:?}"
        );
        assert!(a[12..].iter().all(|&v| v == 0.75), "{a:?}");
        assert!(b[12..].iter().all(|&v| v == 0.25), "{b:?}");
    }
    // a file without the layer: clean aux is one error naming the file and how to get it
    let p = dir.path().join("one.exr");
    write_blender_exr(&p, 2, 2, Layout::MultiPart, "ViewLayer", &main);
    let img = read_passes(&p).unwrap();
    assert!(img.clean_aux.is_none());
    let err = assemble(&img, &"rgb,normal,aux=clean".parse().unwrap(), None).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, DataError::NoCleanAux(_)));
    assert!(
        msg.contains("one.exr") && msg.contains("CleanAux") && msg.contains("--clean-aux"),
        "{msg}"
    );
    // a clean layer without a pass the list needs: the error names the layer and the pass
    let p = dir.path().join("partial.exr");
    let no_normal: Vec<_> = clean
        .iter()
        .filter(|(name, _)| *name != "Normal")
        .cloned()
        .collect();
    write_blender_exr_layers(
        &p,
        2,
        2,
        Layout::MultiPart,
        &[("ViewLayer", &main), ("CleanAux", &no_normal)],
    );
    let img = read_passes(&p).unwrap();
    let msg = assemble(&img, &"rgb,normal,aux=clean".parse().unwrap(), None)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("partial.exr (view layer CleanAux)") && msg.contains("Normal"),
        "{msg}"
    );
    assert!(assemble(&img, &"rgb,normal".parse().unwrap(), None).is_ok());
    // a clean layer at another size than the colour: one error naming both parts
    {
        use exr::prelude::*;
        let part = |name: &str, w: usize| {
            let ch = AnyChannel::new(
                format!("{name}.R").as_str(),
                FlatSamples::F32(vec![0.5; w * w]),
            );
            let mut list = SmallVec::new();
            list.push(ch);
            Layer::new(
                Vec2(w, w),
                LayerAttributes::named(name),
                Encoding::default(),
                AnyChannels::sort(list),
            )
        };
        let p = dir.path().join("sizes.exr");
        Image::from_layers(
            ImageAttributes::new(IntegerBounds::from_dimensions(Vec2(4, 4))),
            vec![part("ViewLayer.Combined", 2), part("CleanAux.Normal", 4)],
        )
        .write()
        .to_file(&p)
        .unwrap();
        let msg = read_passes(&p).unwrap_err().to_string();
        assert!(
            msg.contains("sizes.exr")
                && msg.contains("'CleanAux.Normal' is 4x4")
                && msg.contains("'ViewLayer.Combined' 2x2"),
            "{msg}"
        );
    }
    // rgb alone reads no aux: fine without the layer
    assert!(assemble(&img, &"rgb,aux=clean".parse().unwrap(), None).is_ok());
    // the list's grammar
    for (bad, want) in [
        ("rgb,aux=bright", "unknown aux source 'bright'"),
        ("rgb,aux=clean,aux=noisy", "listed twice"),
    ] {
        let e = bad.parse::<FeatureList>().unwrap_err().to_string();
        assert!(e.contains(want), "{bad}: {e}");
    }
    assert_eq!(
        "rgb,albedo,aux=noisy"
            .parse::<FeatureList>()
            .unwrap()
            .to_string(),
        "rgb,albedo"
    );
}

#[test]
fn missing_pass_names_file_pass_and_what_exists() {
    let dir = tempfile::tempdir().unwrap();
    let mut passes = blender4_passes(4, 1.0);
    passes.retain(|(p, _)| *p != "GlossInd");
    let p = dir.path().join("lacks.exr");
    write_blender_exr(&p, 2, 2, Layout::SinglePart, "ViewLayer", &passes);
    let img = read_passes(&p).unwrap();
    let err =
        lightspeed::data::features::assemble(&img, &FeatureList::default(), None).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, DataError::MissingPass { .. }));
    assert!(
        msg.contains("lacks.exr")
            && msg.contains("'Glossy Indirect'")
            && msg.contains("Glossy Direct"),
        "{msg}"
    );
}

#[test]
fn corrupt_and_truncated_files_are_errors_not_panics() {
    let dir = tempfile::tempdir().unwrap();
    let good = std::fs::read(sample_dir().join("manifest.csv")).unwrap();
    let noisy = Dataset::open(&sample_dir()).unwrap().views[0].noisy.clone();
    let bytes = std::fs::read(&noisy).unwrap();
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("truncated.exr", bytes[..bytes.len() / 2].to_vec()),
        ("header_only.exr", bytes[..200].to_vec()),
        ("not_exr.exr", good.clone()),
        ("empty.exr", vec![]),
        ("flipped.exr", {
            let mut b = bytes.clone();
            for x in b.iter_mut().skip(bytes.len() / 3).take(2000) {
                *x ^= 0x5a;
            }
            b
        }),
    ];
    for (name, data) in cases {
        let p = dir.path().join(name);
        std::fs::write(&p, data).unwrap();
        match read_passes(&p) {
            Err(e) => assert!(e.to_string().contains(name), "{e}"),
            Ok(_) if name == "flipped.exr" => {} // flipped bits inside compressed data may still decode
            Ok(_) => panic!("{name} was read as a valid EXR"),
        }
    }
}

#[test]
fn manifest_integrity_no_point_in_two_splits() {
    let ds = Dataset::open(&sample_dir()).unwrap();
    let mut point_split: BTreeMap<u32, Split> = BTreeMap::new();
    for v in &ds.views {
        let (p, s) = (v.point.unwrap(), v.split.unwrap());
        assert_eq!(
            *point_split.entry(p).or_insert(s),
            s,
            "point {p} in two splits"
        );
    }
    let counts = ds.split_counts();
    for s in Split::ALL {
        assert!(counts[&s].views > 0, "sample has no {s} views");
    }
    // A manifest that puts one point in two splits is rejected, naming the row.
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(sample_dir().join("manifest.csv")).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let header: Vec<&str> = lines[0].split(',').collect();
    let (pi, si) = (
        header.iter().position(|c| *c == "point").unwrap(),
        header.iter().position(|c| *c == "split").unwrap(),
    );
    let first: Vec<String> = lines[1].split(',').map(String::from).collect();
    let mut row2: Vec<String> = lines[2].split(',').map(String::from).collect();
    row2[pi] = first[pi].clone();
    row2[si] = if first[si] == "test" {
        "train".into()
    } else {
        "test".into()
    };
    lines[2] = row2.join(",");
    for v in &ds.views {
        for f in [&v.noisy, v.reference.as_ref().unwrap()] {
            std::fs::copy(f, dir.path().join(f.file_name().unwrap())).unwrap();
        }
    }
    std::fs::write(dir.path().join("manifest.csv"), lines.join("\n")).unwrap();
    let err = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(err.contains("row 3") && err.contains("in both"), "{err}");
}

#[test]
fn differing_resolution_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    write_blender_exr(
        &dir.path().join("a.noisy.exr"),
        4,
        4,
        Layout::MultiPart,
        "ViewLayer",
        &blender4_passes(16, 1.0),
    );
    write_blender_exr(
        &dir.path().join("b.noisy.exr"),
        8,
        4,
        Layout::MultiPart,
        "ViewLayer",
        &blender4_passes(32, 1.0),
    );
    let ds = Dataset::open(dir.path()).unwrap();
    let f = FeatureList::default();
    let first = load_view(&ds.views[0], &f, false, None).unwrap();
    let err = load_view(&ds.views[1], &f, false, Some((first.width, first.height))).unwrap_err();
    assert!(
        err.to_string().contains("b.noisy.exr") && err.to_string().contains("8x4"),
        "{err}"
    );
}

/// A small file whose headers declare a huge data window is refused from its headers, before
/// any pixel buffer is allocated (it aborted asking for 20 GB); the CLI
/// gives one line and exit 2 for it.
#[test]
fn huge_declared_data_window_is_an_error_not_an_abort() {
    let dir = tempfile::tempdir().unwrap();
    let noisy = Dataset::open(&sample_dir()).unwrap().views[0].noisy.clone();
    let mut b = std::fs::read(&noisy).unwrap();
    // every part's dataWindow (box2i: xMin, yMin, xMax, yMax) set to 0..99999
    let key = b"dataWindow\0box2i\0";
    let mut patched = 0;
    let mut i = 0;
    while let Some(at) = b[i..].windows(key.len()).position(|w| w == key) {
        let v = i + at + key.len() + 4; // after the attribute's byte size
        for (k, val) in [0i32, 0, 99_999, 99_999].iter().enumerate() {
            b[v + 4 * k..v + 4 * k + 4].copy_from_slice(&val.to_le_bytes());
        }
        patched += 1;
        i = v + 16;
    }
    assert!(patched > 0, "no dataWindow attribute found");
    let p = dir.path().join("huge.exr");
    std::fs::write(&p, &b).unwrap();
    let e = read_passes(&p).unwrap_err().to_string();
    assert!(e.contains("huge.exr") && e.contains("100000x100000"), "{e}");
    let (rc, _, err) = run_cli(&["dataset", "info", dir.path().to_str().unwrap()]);
    assert_eq!(rc, 2, "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    // the limit is a flag: lowered below the sample's 64x64, a real file is refused the same way
    let small = tempfile::tempdir().unwrap();
    std::fs::copy(&noisy, small.path().join("a.exr")).unwrap();
    let (rc, _, err) = run_cli(&[
        "--max-exr-pixels",
        "1000",
        "dataset",
        "info",
        small.path().to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("at most 1000 pixels per part"), "{err}");
    let (rc, _, err) = run_cli(&["dataset", "info", small.path().to_str().unwrap()]);
    assert_eq!(rc, 0, "{err}");
}

/// The seeded mutation fuzzer (`lightspeed::fuzz`) over the EXR reader and the ONNX import
/// finds no panic in a few hundred cases, and every crasher kept in `tests/fuzz_corpus/` is an
/// error now. Long campaigns: `cargo run --release --example fuzz` (README).
#[test]
fn fuzzed_exr_and_onnx_inputs_are_errors_not_panics() {
    use lightspeed::fuzz::{campaign, exr_target, onnx_target};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let read_all = |dir: &std::path::Path, suffix: &str, max: usize| -> Vec<Vec<u8>> {
        let mut v: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.to_string_lossy().ends_with(suffix))
            .collect();
        v.sort();
        v.truncate(max);
        v.iter().map(|p| std::fs::read(p).unwrap()).collect()
    };
    let corpus_dir = root.join("tests/fuzz_corpus");
    // the kept crashers, each refused with an error
    let exr_crashers = read_all(&corpus_dir, ".exr", 100);
    let onnx_crashers = read_all(&corpus_dir, ".onnx", 100);
    assert!(!exr_crashers.is_empty() && onnx_crashers.len() >= 2);
    for b in &exr_crashers {
        assert!(!exr_target(b), "a kept EXR crasher was read as valid");
    }
    for b in &onnx_crashers {
        assert!(!onnx_target(b), "a kept ONNX crasher was read as valid");
    }
    // fresh mutations of the samples and models
    let mut exr = read_all(&sample_dir(), ".exr", 4);
    exr.extend(exr_crashers);
    let mut onnx = read_all(&root.join("models"), ".onnx", 2);
    assert!(
        onnx_target(&onnx[0]),
        "the shipped model does not pass the ONNX target"
    );
    onnx.extend(onnx_crashers);
    let e = campaign(&exr, 300, 42, None, &exr_target);
    assert_eq!(e.cases, 300);
    assert!(e.panics.is_empty(), "EXR panics: {:?}", e.panics);
    let o = campaign(&onnx, 100, 42, None, &onnx_target);
    assert!(o.panics.is_empty(), "ONNX panics: {:?}", o.panics);
    assert!(
        e.errors > 0 && o.errors > 0,
        "no mutation was refused: the fuzzer is not mutating"
    );
}

#[test]
fn nan_in_an_aux_pass_is_refused_by_denoise_naming_file_and_pass() {
    let dir = tempfile::tempdir().unwrap();
    let mut passes = blender4_passes(64 * 64, 0.5);
    // one NaN normal and a NaN colour pixel: the colour is sanitised, the normal refused
    for (name, chans) in passes.iter_mut() {
        if *name == "Normal" || *name == "Combined" {
            chans[0].1[17] = f32::NAN;
        }
    }
    let p = dir.path().join("view_00001.noisy.exr");
    write_blender_exr(&p, 64, 64, Layout::MultiPart, "ViewLayer", &passes);
    let img = read_passes(&p).unwrap();
    let check = |list: &str| {
        lightspeed::data::features::check_aux_nan(&img, &list.parse().unwrap())
            .map_err(|e| e.to_string())
    };
    assert!(
        check("rgb,albedo,roughness").is_ok(),
        "NaN colour is sanitised"
    );
    let msg = check("rgb,albedo,roughness,normal").unwrap_err();
    assert!(
        msg.contains("view_00001.noisy.exr") && msg.contains("pass 'Normal' holds 1 NaN"),
        "{msg}"
    );
    // the CLI: one line, exit 2, nothing written
    let out = dir.path().join("den");
    let (rc, _, err) = run_cli(&[
        "denoise",
        p.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("pass 'Normal' holds 1 NaN") && err.trim().lines().count() == 1,
        "{err}"
    );
    assert!(!out.exists() || std::fs::read_dir(&out).unwrap().next().is_none());
}
