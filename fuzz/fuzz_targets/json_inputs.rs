//! Fuzz every JSON reader and what runs on what it accepts: ground truth (parse + validate + the
//! dataset checker), detections (validation + COCO evaluation), streaming results (pairing + sAP)
//! and the proxy re-keying. Input: up to three parts separated by 0xFF bytes (GT, dets, results).
//! Nothing may panic.
#![no_main]

use std::path::Path;

use dyronet_data::argoverse::{check_gt, CheckOptions, Layout};
use dyronet_data::coco::check_detections;
use dyronet_data::{json, CocoGt, Detection, StreamResults};
use dyronet_eval::proxy::{rekey, ProxyRule};
use dyronet_eval::stream::{self, StreamOptions};
use dyronet_eval::{CocoIndex, Summary};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut parts = data.split(|&b| b == 0xFF);
    let gt_text = String::from_utf8_lossy(parts.next().unwrap_or_default());
    let dets_text = String::from_utf8_lossy(parts.next().unwrap_or_default());
    let res_text = String::from_utf8_lossy(parts.next().unwrap_or_default());
    let p = Path::new("fuzz.json");

    let _ = json::from_str::<Vec<Detection>>(p, &dets_text);
    let _ = json::from_str::<StreamResults>(p, &res_text);
    let Ok(gt) = json::from_str::<CocoGt>(p, &gt_text) else { return };
    let layout = Layout { annotations: p.to_path_buf(), image_root: Path::new("/nonexistent").to_path_buf() };
    let _ = check_gt(&gt, &layout, &CheckOptions { files: false, ..CheckOptions::default() }, &|_, _| {});
    if gt.validate("fuzz").is_err() || gt.images.len() > 2000 {
        return;
    }
    let Ok(index) = CocoIndex::new(&gt) else { return };
    if let Ok(mut dets) = json::from_str::<Vec<Detection>>(p, &dets_text) {
        if check_detections(&gt, &mut dets, true, "fuzz").is_ok() && dets.len() < 5000 {
            let _ = Summary::from_eval(&index.evaluate(&dets));
            let _ = rekey(&gt, &dets, &ProxyRule::Clean);
            let _ = rekey(&gt, &dets, &ProxyRule::Upstream { skip_ids: vec![] });
        }
    }
    if let Ok(res) = json::from_str::<StreamResults>(p, &res_text) {
        let opts = StreamOptions { lenient: true, ..StreamOptions::default() };
        let _ = stream::evaluate(&gt, &index, &res, &opts, "fuzz");
    }
});
