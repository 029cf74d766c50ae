//! Golden tests against `../shared/fixtures/preprocess` (OpenCV / YOLOX / torch references).
//!
//! Cases are discovered from `preprocess/manifest.json`: every array listed under
//! `arrays.<file>.npz` is a case, its source image found through `sources`, its target size read
//! from the key and the stored shape. Adding an entry to the manifest adds a case.

mod common;

use common::{get, read_npz, Npy};
use dyronet_data::preprocess::{
    decode_bytes, decode_bytes_with, decode_file, frame_difference, letterbox, letterbox_size,
    resize_bilinear_chw_f32, resize_linear, BgrImage, JpegBackend,
};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::PathBuf;

fn dir() -> PathBuf {
    dyronet_data::fixtures::root().join("preprocess")
}

fn manifest() -> Value {
    let p = dir().join("manifest.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| {
        panic!(
            "missing fixture manifest {} ({e}); set DYRONET_FIXTURES",
            p.display()
        )
    });
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// A fixture file that must exist (the panic names it).
fn file(name: &str) -> PathBuf {
    let p = dir().join(name);
    assert!(p.is_file(), "missing fixture file {}", p.display());
    p
}

fn npz(name: &str) -> BTreeMap<String, Npy> {
    read_npz(&file(name)).unwrap_or_else(|e| panic!("{e}"))
}

/// `manifest.arrays[file]` as (key, entry) pairs; panics when the file has no entry.
fn cases<'a>(m: &'a Value, npz_file: &str) -> Vec<(&'a str, &'a Value)> {
    let obj = m["arrays"][npz_file]
        .as_object()
        .unwrap_or_else(|| panic!("manifest has no arrays.{npz_file}"));
    assert!(!obj.is_empty(), "manifest lists no case for {npz_file}");
    obj.iter().map(|(k, v)| (k.as_str(), v)).collect()
}

fn shape(v: &Value) -> Vec<usize> {
    v["shape"]
        .as_array()
        .unwrap_or_else(|| panic!("entry without shape: {v}"))
        .iter()
        .map(|d| d.as_u64().unwrap_or_else(|| panic!("bad dimension {d}")) as usize)
        .collect()
}

/// Splits `<src>_<sep>_<h>x<w>` into the source name and the size.
fn split_key<'a>(key: &'a str, sep: &str) -> (&'a str, usize, usize) {
    let (src, size) = key
        .rsplit_once(&format!("_{sep}_"))
        .unwrap_or_else(|| panic!("key {key:?} is not <src>_{sep}_<h>x<w>"));
    let (h, w) = size
        .split_once('x')
        .and_then(|(h, w)| Some((h.parse().ok()?, w.parse().ok()?)))
        .unwrap_or_else(|| panic!("key {key:?}: bad size {size:?}"));
    (src, h, w)
}

/// The decoded PNG of a source named in `manifest.sources`.
fn source_png(m: &Value, src: &str) -> BgrImage {
    let s = &m["sources"][src];
    let png = s["png"]
        .as_str()
        .unwrap_or_else(|| panic!("manifest.sources.{src} has no png"));
    let img = decode_file(&file(png)).unwrap_or_else(|e| panic!("{e}"));
    let want = shape(&serde_json::json!({"shape": s["shape_hwc"]}));
    assert_eq!(vec![img.height, img.width, 3], want, "{png}: decoded shape");
    img
}

fn count_diff_u8(a: &[u8], b: &[u8]) -> (usize, u8) {
    a.iter().zip(b).fold((0, 0), |(n, mx), (&x, &y)| {
        let d = x.abs_diff(y);
        (n + usize::from(d != 0), mx.max(d))
    })
}

#[test]
fn every_listed_file_exists_with_its_size() {
    let m = manifest();
    let files = m["files"].as_array().expect("manifest.files");
    assert!(!files.is_empty());
    for f in files {
        let name = f["file"].as_str().expect("files[].file");
        let bytes = f["bytes"].as_u64().expect("files[].bytes");
        let p = file(name);
        let len = std::fs::metadata(&p).expect("metadata").len();
        assert_eq!(len, bytes, "{}: size", p.display());
    }
}

/// PNG decoding is lossless, so our decode of the PNG source compared with OpenCV's JPEG decode
/// must give exactly the per-source statistics the manifest records
/// (`sources.*.jpeg_decode_vs_png_source`, computed from `cv2.imread(png)`). A channel swap or any
/// wrong pixel would move them.
#[test]
fn png_decode_reproduces_manifest_statistics() {
    let m = manifest();
    let refs = npz("jpeg_decode.npz");
    let mut checked = 0;
    for (src, s) in m["sources"].as_object().expect("manifest.sources") {
        let img = source_png(&m, src);
        let Some(stats) = s.get("jpeg_decode_vs_png_source") else {
            continue;
        };
        let r = get(&refs, "jpeg_decode.npz", src).unwrap_or_else(|e| panic!("{e}"));
        let r = r.u8().unwrap_or_else(|e| panic!("{src}: {e}"));
        assert_eq!(r.len(), img.data.len(), "{src}: size");
        let (mut sum, mut sq, mut mx) = (0u64, 0u64, 0u8);
        for (&a, &b) in img.data.iter().zip(r) {
            let d = a.abs_diff(b);
            sum += u64::from(d);
            sq += u64::from(d) * u64::from(d);
            mx = mx.max(d);
        }
        let n = r.len() as f64;
        let (mean, rmse) = (sum as f64 / n, (sq as f64 / n).sqrt());
        assert_eq!(
            u64::from(mx),
            stats["max_abs"].as_u64().expect("max_abs"),
            "{src}"
        );
        let close = |a: f64, key: &str| {
            let b = stats[key].as_f64().expect(key);
            assert!(
                (a - b).abs() <= 1e-9 * b.abs().max(1.0),
                "{src}: {key} {a} vs {b}"
            );
        };
        close(mean, "mean_abs");
        close(rmse, "rmse");
        checked += 1;
    }
    assert!(checked > 0, "no source with jpeg_decode_vs_png_source");
}

/// The JPEG decoders of the image-rs ecosystem vs `cv2.imread` (libjpeg-turbo). Bit-exactness is
/// not expected (different IDCT and chroma upsampling implementations); the bound asserted is
/// derived from the measurement printed by this test (`--nocapture`).
#[test]
fn jpeg_decode_close_to_libjpeg_turbo() {
    let m = manifest();
    let refs = npz("jpeg_decode.npz");
    let mut checked = 0;
    let mut bad: Vec<String> = Vec::new();
    for (key, entry) in cases(&m, "jpeg_decode.npz") {
        let jpeg = m["sources"][key]["jpeg"]
            .as_str()
            .unwrap_or_else(|| panic!("manifest.sources.{key}.jpeg missing"));
        let bytes = std::fs::read(file(jpeg)).expect("read");
        let r = get(&refs, "jpeg_decode.npz", key).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.shape, shape(entry), "{key}: stored shape vs manifest");
        let r = r.u8().expect("uint8");

        // jpeg-decoder explicitly: with the `turbojpeg` feature the default is libjpeg-turbo.
        let ours = decode_bytes_with(&bytes, jpeg, JpegBackend::JpegDecoder)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            vec![ours.height, ours.width, 3],
            shape(entry),
            "{jpeg}: shape"
        );
        let zune =
            decode_bytes_with(&bytes, jpeg, JpegBackend::Zune).unwrap_or_else(|e| panic!("{e}"));
        let zs = decode_zune_scalar(&bytes);
        for (name, data) in [
            ("jpeg-decoder", &ours.data),
            ("image/zune-jpeg", &zune.data),
            ("zune-jpeg scalar, BGR", &zs),
        ] {
            let st = stats(data, r);
            println!(
                "{jpeg} [{name}]: {:.3}% exact, mean abs {:.4}, max abs {}, histogram |d|=0..4+ {:?}",
                100.0 * st.exact, st.mean, st.max, st.hist
            );
        }
        // Bounds for the default decoder, from the measurement on these fixtures: 92.4-96.5%
        // exact, mean abs diff 0.044-0.096, max abs diff 3 on every image (differences come from
        // the IDCT's integer rounding, amplified by the triangle chroma upsampling and the colour
        // conversion). A wrong colour matrix, upsampling phase or channel order moves values by
        // tens of levels (the JPEG round trip itself moves them by up to 136-165), so a max of 4
        // and a mean of 0.15 keep a margin over the measurement without hiding such a bug.
        let st = stats(&ours.data, r);
        if st.exact < 0.90 || st.mean > 0.15 || st.max > 4 {
            bad.push(format!(
                "{jpeg} [jpeg-decoder]: {:.3}% exact, mean {}, max {}",
                100.0 * st.exact,
                st.mean,
                st.max
            ));
        }
        // The zune backend: measured 78.6-95.2% exact, mean 0.07-0.30, max 10.
        let st = stats(&zune.data, r);
        if st.exact < 0.75 || st.mean > 0.4 || st.max > 16 {
            bad.push(format!(
                "{jpeg} [zune]: {:.3}% exact, mean {}, max {}",
                100.0 * st.exact,
                st.mean,
                st.max
            ));
        }
        checked += 1;
    }
    assert!(checked > 0);
    assert!(bad.is_empty(), "{bad:#?}");
}

/// libjpeg-turbo through the `turbojpeg` crate (cargo feature `turbojpeg`): the decoder OpenCV
/// uses, with its settings, so every value must equal `cv2.imread`'s. Without the feature the
/// backend is a clear error.
#[test]
fn turbojpeg_decode_bit_exact_with_cv2() {
    let m = manifest();
    let refs = npz("jpeg_decode.npz");
    let mut checked = 0;
    for (key, _) in cases(&m, "jpeg_decode.npz") {
        let jpeg = m["sources"][key]["jpeg"]
            .as_str()
            .unwrap_or_else(|| panic!("manifest.sources.{key}.jpeg missing"));
        let bytes = std::fs::read(file(jpeg)).expect("read");
        let got = decode_bytes_with(&bytes, jpeg, JpegBackend::TurboJpeg);
        if !JpegBackend::TURBOJPEG_AVAILABLE {
            let e = got.expect_err("turbojpeg without the feature");
            assert!(
                e.to_string().contains("turbojpeg") && e.to_string().contains(jpeg),
                "{e}"
            );
            return;
        }
        let got = got.unwrap_or_else(|e| panic!("{e}"));
        let r = get(&refs, "jpeg_decode.npz", key).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(vec![got.height, got.width, 3], r.shape, "{jpeg}: shape");
        let st = stats(&got.data, r.u8().expect("uint8"));
        assert_eq!(
            st.max,
            0,
            "{jpeg}: {:.3}% exact, max abs {}",
            100.0 * st.exact,
            st.max
        );
        checked += 1;
    }
    assert!(checked > 0);
}

struct Stats {
    exact: f64,
    mean: f64,
    max: u8,
    hist: [usize; 5],
}

fn stats(a: &[u8], b: &[u8]) -> Stats {
    assert_eq!(a.len(), b.len(), "size mismatch");
    let mut hist = [0usize; 5];
    let (mut sum, mut max) = (0u64, 0u8);
    for (&x, &y) in a.iter().zip(b) {
        let d = x.abs_diff(y);
        hist[usize::from(d.min(4))] += 1;
        sum += u64::from(d);
        max = max.max(d);
    }
    Stats {
        exact: hist[0] as f64 / a.len() as f64,
        mean: sum as f64 / a.len() as f64,
        max,
        hist,
    }
}

/// zune-jpeg used directly with BGR output and its non-SIMD code paths.
fn decode_zune_scalar(bytes: &[u8]) -> Vec<u8> {
    use zune_jpeg::zune_core::{colorspace::ColorSpace, options::DecoderOptions};
    let opts = DecoderOptions::default()
        .set_use_unsafe(false)
        .jpeg_set_out_colorspace(ColorSpace::BGR);
    let mut d = zune_jpeg::JpegDecoder::new_with_options(std::io::Cursor::new(bytes), opts);
    d.decode().unwrap_or_else(|e| panic!("zune-jpeg: {e}"))
}

#[test]
fn truncated_and_corrupt_jpeg_is_an_error() {
    let m = manifest();
    let (_, s) = m["sources"]
        .as_object()
        .expect("sources")
        .iter()
        .find(|(_, s)| s.get("jpeg").is_some())
        .expect("a source with a JPEG");
    let name = s["jpeg"].as_str().expect("jpeg");
    let bytes = std::fs::read(file(name)).expect("read");
    for cut in [0, 2, 20, 200, bytes.len() / 3] {
        let r = decode_bytes(&bytes[..cut], name);
        let e = r.expect_err(&format!("{name} cut to {cut} bytes decoded"));
        assert!(
            e.to_string().contains(name),
            "error does not name the file: {e}"
        );
    }
    // Corrupt entropy-coded data (the EOI kept): an error or an image, never a panic.
    let mut bad = bytes.clone();
    let mid = bad.len() / 2;
    for b in &mut bad[mid..mid + 64] {
        *b = 0xFF;
    }
    let _ = decode_bytes(&bad, name);
    // Garbage after the SOI marker.
    let mut junk = bytes[..4].to_vec();
    junk.extend_from_slice(&[0x12; 100]);
    junk.extend_from_slice(&[0xFF, 0xD9]);
    assert!(decode_bytes(&junk, name).is_err());
    // A missing file names the path.
    let missing = dir().join("no_such_image.jpg");
    let e = decode_file(&missing).expect_err("missing file");
    assert!(e.to_string().contains("no_such_image.jpg"), "{e}");
}

/// Corrupted copies of every fixture image (bytes overwritten at pseudo-random places, cut at many
/// lengths) decode to an image or an error, never a panic, with both JPEG backends.
#[test]
fn corrupted_images_never_panic() {
    let m = manifest();
    let mut names: Vec<String> = Vec::new();
    for s in m["sources"].as_object().expect("sources").values() {
        for k in ["png", "jpeg"] {
            if let Some(n) = s.get(k).and_then(Value::as_str) {
                names.push(n.to_string());
            }
        }
    }
    // The small images only, to keep the test fast.
    names.retain(|n| std::fs::metadata(dir().join(n)).is_ok_and(|md| md.len() < 100_000));
    assert!(!names.is_empty(), "no small fixture image");
    let mut seed = 0x9e37_79b9_u32;
    let mut rnd = move |n: usize| {
        seed ^= seed << 13;
        seed ^= seed >> 17;
        seed ^= seed << 5;
        seed as usize % n
    };
    let mut errors = 0;
    let mut runs = 0;
    for name in &names {
        let bytes = std::fs::read(file(name)).expect("read");
        for trial in 0..40 {
            let mut b = bytes.clone();
            if trial % 2 == 0 {
                for _ in 0..1 + trial / 4 {
                    let i = rnd(b.len());
                    b[i] = rnd(256) as u8;
                }
            } else {
                b.truncate(rnd(b.len()));
            }
            let mut backends = vec![JpegBackend::JpegDecoder, JpegBackend::Zune];
            if JpegBackend::TURBOJPEG_AVAILABLE {
                backends.push(JpegBackend::TurboJpeg);
            }
            for backend in backends {
                runs += 1;
                match decode_bytes_with(&b, name, backend) {
                    Ok(img) => assert_eq!(img.data.len(), img.height * img.width * 3),
                    Err(e) => {
                        errors += 1;
                        assert!(e.to_string().contains(name.as_str()), "{e}");
                    }
                }
            }
        }
    }
    println!("corrupted decodes: {runs} runs, {errors} errors, no panic");
    assert!(errors > 0, "no corruption was detected at all");
}

#[test]
fn resize_linear_bit_exact() {
    let m = manifest();
    let refs = npz("resize_linear.npz");
    let mut srcs: BTreeMap<String, BgrImage> = BTreeMap::new();
    let mut failures = Vec::new();
    for (key, entry) in cases(&m, "resize_linear.npz") {
        let (src, h, w) = split_key(key, "to");
        assert_eq!(shape(entry), vec![h, w, 3], "{key}: manifest shape vs key");
        let img = srcs
            .entry(src.to_string())
            .or_insert_with(|| source_png(&m, src));
        let r = get(&refs, "resize_linear.npz", key).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.shape, vec![h, w, 3], "{key}: stored shape");
        let out = resize_linear(img, h, w);
        assert_eq!((out.height, out.width), (h, w));
        let (n, mx) = count_diff_u8(&out.data, r.u8().expect("uint8"));
        println!("resize {key}: {n} differing values (max abs {mx})");
        if n != 0 {
            failures.push(format!("{key}: {n} values differ, max {mx}"));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn letterbox_bit_exact() {
    let m = manifest();
    let refs = npz("letterbox.npz");
    let mut srcs: BTreeMap<String, BgrImage> = BTreeMap::new();
    let mut failures = Vec::new();
    for (key, entry) in cases(&m, "letterbox.npz") {
        let (src, ch, cw) = split_key(key, "in");
        assert_eq!(
            shape(entry),
            vec![3, ch, cw],
            "{key}: manifest shape vs key"
        );
        let img = srcs
            .entry(src.to_string())
            .or_insert_with(|| source_png(&m, src));
        let want = get(&refs, "letterbox.npz", key).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(want.shape, vec![3, ch, cw], "{key}: stored shape");
        let (out, r) = letterbox(img, ch, cw);
        if let Some(mr) = entry["r"].as_f64() {
            assert_eq!(r, mr, "{key}: r");
        }
        if let Some(hw) = entry["resized_hw"].as_array() {
            let ((nh, nw), _) = letterbox_size(img.height, img.width, ch, cw);
            let hw: Vec<u64> = hw.iter().filter_map(Value::as_u64).collect();
            assert_eq!(vec![nh as u64, nw as u64], hw, "{key}: resized size");
        }
        let want = want.f32().expect("float32");
        assert_eq!(out.len(), want.len(), "{key}: length");
        let n = out
            .iter()
            .zip(want)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        println!("letterbox {key}: r = {r}, {n} differing values");
        if n != 0 {
            failures.push(format!("{key}: {n} values differ"));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn frame_difference_and_torch_bilinear() {
    let m = manifest();
    let fd = &m["framediff"];
    let prev_png = fd["frame_t_minus_1"]
        .as_str()
        .expect("framediff.frame_t_minus_1");
    let cur_png = fd["frame_t"].as_str().expect("framediff.frame_t");
    let hw: Vec<usize> = fd["input_size_hw"]
        .as_array()
        .expect("framediff.input_size_hw")
        .iter()
        .filter_map(|v| v.as_u64().map(|x| x as usize))
        .collect();
    let (ch, cw) = (hw[0], hw[1]);
    let refs = npz("framediff.npz");
    let arrays = cases(&m, "framediff.npz");
    let entry = |k: &str| {
        arrays
            .iter()
            .find(|(key, _)| *key == k)
            .map(|(_, v)| *v)
            .unwrap_or_else(|| panic!("manifest arrays.framediff.npz lacks {k}"))
    };

    let prev = decode_file(&file(prev_png)).unwrap_or_else(|e| panic!("{e}"));
    let cur = decode_file(&file(cur_png)).unwrap_or_else(|e| panic!("{e}"));
    let (lp, _) = letterbox(&prev, ch, cw);
    let (lc, _) = letterbox(&cur, ch, cw);

    let want_lc =
        get(&refs, "framediff.npz", "frame_t_letterbox").unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(want_lc.shape, shape(entry("frame_t_letterbox")));
    assert_eq!(
        lc.as_slice(),
        want_lc.f32().expect("f32"),
        "frame t letterbox"
    );

    let diff = frame_difference(&lc, &lp).expect("same shape");
    let want_diff = get(&refs, "framediff.npz", "diff").unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(want_diff.shape, shape(entry("diff")));
    assert_eq!(diff.as_slice(), want_diff.f32().expect("f32"), "diff");

    let key = "diff_100x100_antialias_false";
    let want = get(&refs, "framediff.npz", key).unwrap_or_else(|e| panic!("{e}"));
    let sh = shape(entry(key));
    assert_eq!(want.shape, sh);
    let (oh, ow) = (sh[2], sh[3]);
    let out = resize_bilinear_chw_f32(&diff, 3, ch, cw, oh, ow).expect("resize");
    let want = want.f32().expect("f32");
    assert_eq!(out.len(), want.len());
    let (mut max, mut at, mut exact) = (0f32, 0, 0);
    for (i, (a, b)) in out.iter().zip(want).enumerate() {
        let d = (a - b).abs();
        exact += usize::from(a.to_bits() == b.to_bits());
        if d > max {
            (max, at) = (d, i);
        }
    }
    println!(
        "{key}: max abs err {max:e} at {at} (ours {}, torch {}), {exact}/{} bit-identical",
        out[at],
        want[at],
        out.len()
    );
    assert!(max <= 1e-4, "{key}: max abs error {max}");
}
