//! The fast evaluator against the loop-for-loop pycocotools transliteration on random inputs:
//! precision and recall arrays must be bit-identical.

use dyronet_data::samples::SplitMix64;
use dyronet_data::{Annotation, Category, CocoGt, Detection, Image};
use dyronet_eval::params::AreaRange;
use dyronet_eval::{reference, CocoIndex, Params};
use proptest::prelude::*;

mod common;

/// The workspace's SplitMix64, so one proptest seed describes a whole case.
struct Rng(SplitMix64);
impl Rng {
    fn unit(&mut self) -> f64 {
        self.0.next_f64()
    }
    fn below(&mut self, n: u64) -> u64 {
        self.0.below(n.max(1))
    }
}

fn random_case(seed: u64) -> (CocoGt, Vec<Detection>) {
    let mut r = Rng(SplitMix64::new(seed));
    let n_img = 1 + r.below(6) as i64;
    let n_cat = 1 + r.below(3) as i64;
    let images = (0..n_img)
        .map(|i| Image {
            id: 10 + i * 3,
            width: None,
            height: None,
            file_name: None,
            sid: None,
            fid: None,
            name: None,
            extra: Default::default(),
        })
        .collect();
    let categories = (0..n_cat)
        .map(|c| Category {
            id: c * 2 + 1,
            name: format!("c{c}"),
        })
        .collect();
    let mut annotations = Vec::new();
    let mut gt_boxes = Vec::new();
    // Annotation ids start at 0 sometimes, to exercise the id-0 quirk.
    let first_id = r.below(2) as i64;
    for _ in 0..r.below(14) {
        let (x, y) = (r.unit() * 60.0, r.unit() * 60.0);
        let (w, h) = (2.0 + r.unit() * 40.0, 2.0 + r.unit() * 40.0);
        let image_id = 10 + r.below(n_img as u64) as i64 * 3;
        let category_id = r.below(n_cat as u64) as i64 * 2 + 1;
        // Area field sometimes differs from w*h; sometimes lands exactly on a range bound.
        let area = match r.below(5) {
            0 => 1024.0,
            1 => w * h * 0.5,
            _ => w * h,
        };
        let iscrowd = r.below(8) == 0;
        annotations.push(Annotation {
            id: first_id + annotations.len() as i64,
            image_id,
            category_id,
            bbox: [x, y, w, h],
            area: Some(area),
            iscrowd,
            ignore: None,
            track: None,
        });
        gt_boxes.push((image_id, category_id, [x, y, w, h]));
    }
    let mut dets = Vec::new();
    for _ in 0..r.below(40) {
        // Half the detections jitter a GT box, the rest are random; scores are coarse to force ties.
        let (image_id, category_id, b) = if !gt_boxes.is_empty() && r.below(2) == 0 {
            let (i, c, b) = gt_boxes[r.below(gt_boxes.len() as u64) as usize];
            let j = |r: &mut Rng| (r.unit() - 0.5) * 6.0;
            (
                i,
                c,
                [
                    b[0] + j(&mut r),
                    b[1] + j(&mut r),
                    (b[2] + j(&mut r)).max(0.5),
                    (b[3] + j(&mut r)).max(0.5),
                ],
            )
        } else {
            let i = 10 + r.below(n_img as u64) as i64 * 3;
            let c = r.below(n_cat as u64 + 1) as i64 * 2 + 1; // sometimes an undeclared category
            (
                i,
                c,
                [
                    r.unit() * 60.0,
                    r.unit() * 60.0,
                    1.0 + r.unit() * 40.0,
                    1.0 + r.unit() * 40.0,
                ],
            )
        };
        let score = (r.below(6) as f64) / 5.0;
        dets.push(Detection {
            image_id,
            category_id,
            bbox: b,
            score,
        });
    }
    let gt = CocoGt {
        images,
        annotations,
        categories,
        sequences: None,
        seq_dirs: None,
    };
    (gt, dets)
}

fn small_params() -> Params {
    Params {
        max_dets: vec![1, 2, 4],
        area_rngs: vec![
            AreaRange::new("all", 0.0, 1e10),
            AreaRange::new("small", 0.0, 1024.0),
            AreaRange::new("medium", 1024.0, 2000.0),
            AreaRange::new("large", 2000.0, 1e10),
        ],
        ..Params::default()
    }
}

fn assert_same(gt: &CocoGt, dets: &[Detection], params: Params) -> Result<(), TestCaseError> {
    let fast = CocoIndex::with_params(gt, params.clone())
        .expect("index")
        .evaluate(dets);
    let slow = reference::evaluate(gt, dets, &params);
    prop_assert_eq!(fast.num_detections, slow.num_detections);
    for (i, (a, b)) in fast.precision.iter().zip(&slow.precision).enumerate() {
        prop_assert!(
            a.to_bits() == b.to_bits(),
            "precision[{}]: fast {} vs reference {}",
            i,
            a,
            b
        );
    }
    for (i, (a, b)) in fast.recall.iter().zip(&slow.recall).enumerate() {
        prop_assert!(
            a.to_bits() == b.to_bits(),
            "recall[{}]: fast {} vs reference {}",
            i,
            a,
            b
        );
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn fast_equals_reference_default_params(seed in any::<u64>()) {
        let (gt, dets) = random_case(seed);
        assert_same(&gt, &dets, Params::default())?;
    }

    #[test]
    fn fast_equals_reference_small_maxdets(seed in any::<u64>()) {
        let (gt, dets) = random_case(seed);
        assert_same(&gt, &dets, small_params())?;
    }

    /// An accumulation over a random multiset of the images (counts 0..=3) against the reference
    /// on the annotation file with every image literally copied (annotation ids from 1: the id-0
    /// quirk does not survive renumbering).
    #[test]
    fn multiset_equals_reference_on_duplicated_images(seed in any::<u64>(), cseed in any::<u64>()) {
        let (mut gt, dets) = random_case(seed);
        for a in &mut gt.annotations {
            a.id += 1;
        }
        let mut r = SplitMix64::new(cseed);
        let counts: Vec<u32> = (0..gt.images.len()).map(|_| r.below(4) as u32).collect();
        let params = small_params();
        let index = CocoIndex::with_params(&gt, params.clone()).expect("index");
        let fast = index
            .evaluate_images(&dets, dyronet_eval::DetArea::F64)
            .accumulate_multiset(&counts)
            .expect("counts");
        let (g, dd) = common::duplicated(&gt, &dets, &counts);
        let slow = reference::evaluate(&g, &dd, &params);
        for (i, (a, b)) in fast.precision.iter().zip(&slow.precision).enumerate() {
            prop_assert!(a.to_bits() == b.to_bits(), "precision[{}]: fast {} vs reference {} (counts {:?})", i, a, b, counts);
        }
        for (i, (a, b)) in fast.recall.iter().zip(&slow.recall).enumerate() {
            prop_assert!(a.to_bits() == b.to_bits(), "recall[{}]: fast {} vs reference {}", i, a, b);
        }
    }
}
