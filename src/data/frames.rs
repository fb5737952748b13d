//! The one frame loader: views of a split, spread evenly, assembled for a feature list, with
//! their references and the noisy radiance (the baseline every table starts from). `bench`,
//! `eval`, int8 calibration and the trainer all load through it.

use super::{features, read_passes, spread_evenly, DataError, Dataset, FeatureList, Split};

/// Frames of a dataset split, assembled for one feature list.
#[derive(Default, Clone)]
pub struct Frames {
    pub w: usize,
    pub h: usize,
    /// The noisy files' names, in load order.
    pub names: Vec<String>,
    /// N×C×H×W raw features (before any model transform).
    pub inputs: Vec<f32>,
    /// 1-spp linear radiance (the noisy baseline), 3×H×W each: the `rgb` feature's channels,
    /// or read from the file when the list has no `rgb`.
    pub noisy: Vec<Vec<f32>>,
    /// 512-spp linear references, 3×H×W each.
    pub refs: Vec<Vec<f32>>,
}

impl Frames {
    pub fn len(&self) -> usize {
        self.names.len()
    }
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }
}

/// Load up to `limit` views (0 = all, spread evenly, [`spread_evenly`]) of `split` (None:
/// all) with their references. Every frame must have the first one's size, a multiple of
/// `multiple` in both directions (2^depth for training; 1 where the runtime pads).
pub fn load_frames(
    ds: &Dataset,
    split: Option<Split>,
    list: &FeatureList,
    limit: usize,
    multiple: usize,
) -> Result<Frames, DataError> {
    let views = spread_evenly(&ds.split(split)?, limit);
    let label = match split {
        Some(s) => format!("loading {s}"),
        None => "loading".into(),
    };
    let pb = crate::progress_bar(views.len() as u64, &label);
    let rgb0 = {
        let mut c = 0;
        let mut at = None;
        for &f in &list.0 {
            if f == features::Feature::Rgb {
                at = Some(c);
            }
            c += f.channels();
        }
        at
    };
    let mut f = Frames {
        w: 0,
        h: 0,
        names: vec![],
        inputs: vec![],
        noisy: vec![],
        refs: vec![],
    };
    let mut size = None;
    for v in views {
        let s = super::dataset::load_view(v, list, true, size)?;
        let (w, h) = (s.width, s.height);
        if !w.is_multiple_of(multiple) || !h.is_multiple_of(multiple) {
            return Err(DataError::Multiple {
                path: v.noisy.clone(),
                w,
                h,
                multiple,
            });
        }
        size = Some((w, h));
        let hw = w * h;
        let noisy = match rgb0 {
            Some(c) => s.input[c * hw..(c + 3) * hw].to_vec(),
            None => {
                let rgb = FeatureList(vec![features::Feature::Rgb], Default::default());
                features::assemble(&read_passes(&v.noisy)?, &rgb, None)?.0
            }
        };
        debug_assert_eq!(s.input.len(), list.channels() * hw);
        f.w = w;
        f.h = h;
        f.names.push(
            v.noisy
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("?")
                .to_string(),
        );
        f.inputs.extend(s.input);
        f.noisy.push(noisy);
        f.refs.push(s.target.expect("loaded with target"));
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(f)
}
