//! Image decoding and preprocessing with OpenCV / YOLOX semantics (SPEC §5.6, §5.7).
//!
//! * [`BgrImage`], [`decode_bytes`], [`decode_file`]: JPEG / PNG to an HWC uint8 BGR array, the
//!   channel order `cv2.imread` returns.
//! * [`resize_linear`]: a bit-exact re-implementation of `cv2.resize(..., INTER_LINEAR)` on 8-bit
//!   3-channel images (OpenCV's fixed-point path, including the rounding of its SIMD kernel).
//! * [`letterbox`]: YOLOX / StreamYOLO `preproc` (top-left paste on a 114 canvas, CHW float32, BGR,
//!   raw 0..255). [`plain_resize_chw`]: the StreamYOLO real-time script's plain resize.
//! * [`resize_bilinear_chw_f32`]: `torch.nn.functional.interpolate(mode="bilinear",
//!   align_corners=False, antialias=False)` on a CHW float32 tensor (the speed router's resize of
//!   the frame difference, and the multi-scale batch resize).
//! * [`frame_difference`], [`multiscale_size`].
//!
//! Sizes are always given height first, then width.

use crate::DataError;
use std::io::Cursor;
use std::path::Path;

/// Value of the letterbox padding (YOLOX `preproc`: `np.ones(...) * 114`).
pub const PAD_VALUE: u8 = 114;

/// An 8-bit 3-channel image in HWC layout and **BGR** order (what `cv2.imread` returns).
///
/// Invariant (checked by [`BgrImage::new`]): `data.len() == height * width * 3`. Pixel `(y, x)`
/// channel `c` (0 = blue, 1 = green, 2 = red) is `data[(y * width + x) * 3 + c]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BgrImage {
    pub height: usize,
    pub width: usize,
    pub data: Vec<u8>,
}

impl BgrImage {
    /// Wraps an HWC BGR buffer, checking its length against the size.
    pub fn new(height: usize, width: usize, data: Vec<u8>) -> Result<Self, DataError> {
        let want = height
            .checked_mul(width)
            .and_then(|n| n.checked_mul(3))
            .ok_or_else(|| DataError::invalid("BgrImage", "size overflows"))?;
        if data.len() != want {
            return Err(DataError::invalid(
                "BgrImage",
                format!(
                    "{height}x{width}x3 needs {want} bytes, buffer has {}",
                    data.len()
                ),
            ));
        }
        Ok(Self {
            height,
            width,
            data,
        })
    }

    /// An image filled with one value in every channel.
    pub fn filled(height: usize, width: usize, value: u8) -> Self {
        Self {
            height,
            width,
            data: vec![value; height * width * 3],
        }
    }

    /// The image as CHW float32 (BGR planes, values 0..255), `3 * height * width` values: the
    /// `img.transpose(2, 0, 1).astype(np.float32)` of the upstream code.
    pub fn to_chw_f32(&self) -> Vec<f32> {
        let plane = self.height * self.width;
        let mut out = vec![0f32; 3 * plane];
        let (b, gr) = out.split_at_mut(plane);
        let (g, r) = gr.split_at_mut(plane);
        for (((px, b), g), r) in self.data.chunks_exact(3).zip(b).zip(g).zip(r) {
            *b = f32::from(px[0]);
            *g = f32::from(px[1]);
            *r = f32::from(px[2]);
        }
        out
    }
}

// ---------------------------------------------------------------------------------------------
// Decoding
// ---------------------------------------------------------------------------------------------

/// Which JPEG decoder [`decode_bytes_with`] uses. Measured against `cv2.imread` (OpenCV 5.1.0,
/// libjpeg-turbo 3.1.2) by `bench/jpeg_decode.sh`, numbers in `bench/results/jpeg_decode.md`:
///
/// * [`JpegBackend::JpegDecoder`] (the `jpeg-decoder` crate, the default without the `turbojpeg`
///   feature): on colour files 92.4-98.4% of the values identical to `cv2.imread` (92.4-96.5% on
///   the `preprocess` fixtures, q90 4:2:0, mean abs diff 0.04-0.10), max abs diff 3-4; exact on
///   the nuScenes grey fixtures. Its chroma upsampling is the libjpeg "fancy" (triangle) filter,
///   which is where most of the gap to zune-jpeg comes from.
/// * [`JpegBackend::Zune`] (zune-jpeg through the `image` crate): 78.6-99.7% identical on colour
///   files, max 13; faster than jpeg-decoder on colour, 5x slower on grey.
/// * [`JpegBackend::TurboJpeg`] (libjpeg-turbo 3.1 through the `turbojpeg` crate, the library
///   OpenCV itself decodes with, same default settings: accurate integer IDCT, fancy upsampling):
///   bit-identical to `cv2.imread` on all 76 measured files (colour 4:2:0 / 4:2:2 / 4:4:4,
///   progressive, restart markers, grey, odd sizes), and the fastest. Only with the cargo feature
///   `turbojpeg` (dyronet-data), whose build compiles the bundled libjpeg-turbo with cmake and
///   nasm; without it this backend returns an error saying so. With the feature it is the
///   default; the feature is not on by default because cmake and nasm would then be required
///   build tools for everyone, CI included (see the results file).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JpegBackend {
    JpegDecoder,
    Zune,
    TurboJpeg,
}

impl Default for JpegBackend {
    /// [`JpegBackend::TurboJpeg`] when built in (bit-exact with `cv2.imread`), else
    /// [`JpegBackend::JpegDecoder`] (the closest of the pure-Rust decoders).
    fn default() -> Self {
        if Self::TURBOJPEG_AVAILABLE {
            Self::TurboJpeg
        } else {
            Self::JpegDecoder
        }
    }
}

impl JpegBackend {
    /// Whether [`JpegBackend::TurboJpeg`] is built in (the `turbojpeg` cargo feature).
    pub const TURBOJPEG_AVAILABLE: bool = cfg!(feature = "turbojpeg");
}

/// Decodes a JPEG or PNG held in memory into a [`BgrImage`] with the default [`JpegBackend`].
/// `origin` (a file name, usually) names the image in errors.
///
/// Mirrors `cv2.imread(path)` with the default `IMREAD_COLOR`: grey images are expanded to three
/// equal channels, an alpha channel is dropped (not composited), CMYK JPEGs are converted as
/// OpenCV does, and the EXIF orientation is applied. 16-bit PNG samples are reduced to 8 bits by
/// the `image` crate's rounding (`v * 255 / 65535`); OpenCV's own conversion may differ by 1 on
/// such files.
///
/// Corrupt or truncated data gives [`DataError::Invalid`], never a panic. Deliberate difference:
/// a JPEG whose entropy-coded data ends without the EOI marker (a truncated file) is rejected,
/// where libjpeg only warns ("Premature end of JPEG file") and OpenCV returns the image with the
/// missing part filled in grey.
/// An image or network size written `HEIGHTxWIDTH` (`600x960`; `X` also separates), both whole
/// numbers above zero — the one size syntax of every command.
pub fn parse_hw(s: &str) -> Result<(usize, usize), String> {
    let (h, w) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{s:?} is not HEIGHTxWIDTH, e.g. 600x960"))?;
    let side = |v: &str, what: &str| -> Result<usize, String> {
        match v.trim().parse::<usize>() {
            Ok(n) if n > 0 => Ok(n),
            Ok(_) => Err(format!("{what} in {s:?} must be above zero")),
            Err(_) => Err(format!("{what} {v:?} in {s:?} is not a whole number")),
        }
    };
    Ok((side(h, "height")?, side(w, "width")?))
}

pub fn decode_bytes(bytes: &[u8], origin: &str) -> Result<BgrImage, DataError> {
    decode_bytes_with(bytes, origin, JpegBackend::default())
}

/// [`decode_bytes`] with an explicit JPEG decoder (PNG always goes through the `image` crate).
pub fn decode_bytes_with(
    bytes: &[u8],
    origin: &str,
    backend: JpegBackend,
) -> Result<BgrImage, DataError> {
    let decode = || {
        if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
            check_jpeg_complete(bytes, origin)?;
            match backend {
                JpegBackend::JpegDecoder => decode_jpeg_decoder(bytes, origin),
                JpegBackend::Zune => {
                    decode_with_image_crate(bytes, origin, image::ImageFormat::Jpeg)
                }
                JpegBackend::TurboJpeg => decode_turbojpeg(bytes, origin),
            }
        } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            decode_with_image_crate(bytes, origin, image::ImageFormat::Png)
        } else {
            Err(DataError::invalid(
                origin,
                "cannot decode image: not a JPEG or PNG file",
            ))
        }
    };
    // The decoders are meant to return errors on bad data; should one of them panic on some
    // corrupt file anyway, that is still reported as this file's decode error.
    std::panic::catch_unwind(decode).unwrap_or_else(|payload| {
        let why = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "decoder panicked".into());
        Err(DataError::invalid(
            origin,
            format!("cannot decode image (corrupt data; decoder panicked: {why})"),
        ))
    })
}

fn decode_error(origin: &str, what: &str, e: &dyn std::fmt::Display) -> DataError {
    DataError::invalid(origin, format!("cannot decode image ({what}): {e}"))
}

/// Rejects a JPEG that has no EOI marker after its first scan. The header segments are walked by
/// their lengths (so an EXIF thumbnail cannot be mistaken for the scan); inside entropy-coded
/// data every 0xFF is followed by 0x00 or a marker, so `FF D9` there can only be the real EOI.
fn check_jpeg_complete(bytes: &[u8], origin: &str) -> Result<(), DataError> {
    let truncated = |at: usize| {
        DataError::invalid(
            origin,
            format!(
                "cannot decode image: truncated JPEG (headers end at byte {at} of {})",
                bytes.len()
            ),
        )
    };
    let mut i = 2; // after SOI
    loop {
        // Markers may be preceded by fill bytes 0xFF.
        if bytes.get(i) != Some(&0xFF) {
            return Err(DataError::invalid(
                origin,
                format!("cannot decode image: corrupt JPEG (no marker at byte {i})"),
            ));
        }
        while bytes.get(i) == Some(&0xFF) {
            i += 1;
        }
        let Some(&marker) = bytes.get(i) else {
            return Err(truncated(i));
        };
        i += 1;
        match marker {
            0xD9 => return Ok(()), // EOI before any scan: the decoder will complain
            0x01 | 0xD0..=0xD7 => continue, // TEM / RSTn carry no length
            _ => {}
        }
        let len = match bytes.get(i..i + 2) {
            Some(b) => usize::from(u16::from_be_bytes([b[0], b[1]])),
            None => return Err(truncated(i)),
        };
        if len < 2 || i + len > bytes.len() {
            return Err(truncated(i));
        }
        i += len;
        if marker == 0xDA {
            // SOS: the rest holds the scans; look for EOI.
            return if bytes[i..].windows(2).any(|w| w == [0xFF, 0xD9]) {
                Ok(())
            } else {
                Err(DataError::invalid(
                    origin,
                    format!(
                        "cannot decode image: truncated JPEG (no end-of-image marker in {} bytes)",
                        bytes.len()
                    ),
                ))
            };
        }
    }
}

/// PNG, or JPEG through zune-jpeg, via the `image` crate; RGB -> BGR.
fn decode_with_image_crate(
    bytes: &[u8],
    origin: &str,
    format: image::ImageFormat,
) -> Result<BgrImage, DataError> {
    use image::ImageDecoder;
    let mut reader = image::ImageReader::new(Cursor::new(bytes));
    reader.set_format(format);
    let mut decoder = reader
        .into_decoder()
        .map_err(|e| decode_error(origin, "header", &e))?;
    // cv2.imread applies the EXIF orientation unless IMREAD_IGNORE_ORIENTATION is given.
    let orientation = decoder
        .orientation()
        .unwrap_or(image::metadata::Orientation::NoTransforms);
    let mut img =
        image::DynamicImage::from_decoder(decoder).map_err(|e| decode_error(origin, "data", &e))?;
    img.apply_orientation(orientation);
    let rgb = img.into_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let mut data = rgb.into_raw();
    for px in data.chunks_exact_mut(3) {
        px.swap(0, 2);
    }
    BgrImage::new(h, w, data)
}

/// JPEG through the `jpeg-decoder` crate, converted to BGR the way OpenCV's JPEG reader does.
fn decode_jpeg_decoder(bytes: &[u8], origin: &str) -> Result<BgrImage, DataError> {
    use jpeg_decoder::PixelFormat;
    let mut dec = jpeg_decoder::Decoder::new(bytes);
    let px = dec.decode().map_err(|e| decode_error(origin, "data", &e))?;
    let info = dec
        .info()
        .ok_or_else(|| DataError::invalid(origin, "cannot decode image: no frame header"))?;
    let (h, w) = (usize::from(info.height), usize::from(info.width));
    let n = h * w;
    let mut data = Vec::with_capacity(n * 3);
    let short = || {
        DataError::invalid(
            origin,
            "cannot decode image: decoder returned too few pixels",
        )
    };
    match info.pixel_format {
        PixelFormat::RGB24 => {
            let px = px.get(..n * 3).ok_or_else(short)?;
            data.extend(px.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0]]));
        }
        PixelFormat::L8 => {
            let px = px.get(..n).ok_or_else(short)?;
            data.extend(px.iter().flat_map(|&v| [v, v, v]));
        }
        PixelFormat::L16 => {
            // Big-endian 16-bit samples; OpenCV keeps the high byte for an 8-bit result.
            let px = px.get(..n * 2).ok_or_else(short)?;
            data.extend(px.chunks_exact(2).flat_map(|p| [p[0], p[0], p[0]]));
        }
        PixelFormat::CMYK32 => {
            // OpenCV's CMYK -> BGR for (Adobe, inverted) CMYK JPEGs:
            // channel = k - ((255 - channel) * k >> 8).
            let px = px.get(..n * 4).ok_or_else(short)?;
            data.extend(px.chunks_exact(4).flat_map(cmyk_to_bgr));
        }
    }
    let orientation = dec
        .exif_data()
        .and_then(image::metadata::Orientation::from_exif_chunk)
        .unwrap_or(image::metadata::Orientation::NoTransforms);
    oriented(h, w, data, orientation, origin)
}

/// OpenCV's CMYK -> BGR for (Adobe, inverted) CMYK JPEGs, per channel:
/// `channel = k - ((255 - channel) * k >> 8)`; `px` is C, M, Y, K.
fn cmyk_to_bgr(px: &[u8]) -> [u8; 3] {
    let f = |c: u8, k: u8| {
        let (c, k) = (u32::from(c), u32::from(k));
        (k - (((255 - c) * k) >> 8)) as u8
    };
    [f(px[2], px[3]), f(px[1], px[3]), f(px[0], px[3])]
}

/// JPEG through libjpeg-turbo (the `turbojpeg` crate), as `cv2.imread` decodes: straight to BGR
/// (grey expanded to three channels by libjpeg-turbo, as OpenCV asks it to), CMYK / YCCK through
/// [`cmyk_to_bgr`], then the EXIF orientation.
#[cfg(feature = "turbojpeg")]
fn decode_turbojpeg(bytes: &[u8], origin: &str) -> Result<BgrImage, DataError> {
    use turbojpeg::{Colorspace, PixelFormat};
    let mut dec =
        turbojpeg::Decompressor::new().map_err(|e| decode_error(origin, "libjpeg-turbo", &e))?;
    let head = dec
        .read_header(bytes)
        .map_err(|e| decode_error(origin, "header", &e))?;
    let (h, w) = (head.height, head.width);
    // The buffer is allocated from the header's size: refuse what cv2.imread refuses
    // (CV_IO_MAX_IMAGE_PIXELS, 2^30 pixels by default) rather than try a huge allocation.
    if w.saturating_mul(h) > 1 << 30 {
        return Err(DataError::invalid(
            origin,
            format!("cannot decode image: {w}x{h} exceeds OpenCV's limit of 2^30 pixels"),
        ));
    }
    let cmyk = matches!(head.colorspace, Colorspace::CMYK | Colorspace::YCCK);
    let format = if cmyk {
        PixelFormat::CMYK
    } else {
        PixelFormat::BGR
    };
    let pitch = w * format.size();
    let mut image = turbojpeg::Image {
        pixels: vec![0u8; h * pitch],
        width: w,
        pitch,
        height: h,
        format,
    };
    dec.decompress(bytes, image.as_deref_mut())
        .map_err(|e| decode_error(origin, "data", &e))?;
    let data = if cmyk {
        image.pixels.chunks_exact(4).flat_map(cmyk_to_bgr).collect()
    } else {
        image.pixels
    };
    // libjpeg-turbo does not read EXIF; the orientation comes from jpeg-decoder's header parser
    // (headers only, no entropy decoding).
    let mut info = jpeg_decoder::Decoder::new(bytes);
    let orientation = info
        .read_info()
        .ok()
        .and_then(|()| info.exif_data())
        .and_then(image::metadata::Orientation::from_exif_chunk)
        .unwrap_or(image::metadata::Orientation::NoTransforms);
    oriented(h, w, data, orientation, origin)
}

#[cfg(not(feature = "turbojpeg"))]
fn decode_turbojpeg(_bytes: &[u8], origin: &str) -> Result<BgrImage, DataError> {
    Err(DataError::invalid(
        origin,
        "cannot decode image: the turbojpeg JPEG decoder is not built in (build with the cargo \
         feature `dyronet-data/turbojpeg`, which needs cmake and nasm)",
    ))
}

/// An HWC image (any channel order) with an EXIF orientation applied.
fn oriented(
    h: usize,
    w: usize,
    data: Vec<u8>,
    orientation: image::metadata::Orientation,
    origin: &str,
) -> Result<BgrImage, DataError> {
    if orientation == image::metadata::Orientation::NoTransforms {
        return BgrImage::new(h, w, data);
    }
    // The geometric transform does not care about the channel order.
    let buf = image::RgbImage::from_raw(w as u32, h as u32, data)
        .ok_or_else(|| DataError::invalid(origin, "cannot decode image: bad buffer size"))?;
    let mut img = image::DynamicImage::ImageRgb8(buf);
    img.apply_orientation(orientation);
    let rgb = img.into_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    BgrImage::new(h, w, rgb.into_raw())
}

/// Reads and decodes a JPEG or PNG file; errors name the file. See [`decode_bytes`].
pub fn decode_file(path: &Path) -> Result<BgrImage, DataError> {
    let bytes = std::fs::read(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode_bytes(&bytes, &path.display().to_string())
}

// ---------------------------------------------------------------------------------------------
// cv2.resize INTER_LINEAR, bit-exact
// ---------------------------------------------------------------------------------------------

/// Fixed-point precision of OpenCV's linear resize weights (`INTER_RESIZE_COEF_BITS = 11`).
const COEF_SCALE: f32 = 2048.0;

/// One output coordinate of the linear resize: the first source index and the two 11-bit
/// weights (the second source index is `i0 + 1`, clamped by the caller).
#[derive(Debug, Clone, Copy)]
struct Tap {
    i0: isize,
    w0: i32,
    w1: i32,
}

/// `cvRound`-style weights from the fractional part (`saturate_cast<short>(f * 2048)`, round half
/// to even as the FPU does).
fn weights(f: f32) -> (i32, i32) {
    (
        ((1.0 - f) * COEF_SCALE).round_ties_even() as i32,
        (f * COEF_SCALE).round_ties_even() as i32,
    )
}

/// The taps of one axis, following `cv::resize`'s `resizeGeneric` set-up: `scale = 1 / (out /
/// in)` in f64, `f = (float)((d + 0.5) * scale - 0.5)`, `i0 = floor(f)`, `f -= i0`.
/// `clamp_weights` is the horizontal rule (an index outside `[0, n_in - 2]` is moved to the edge
/// and its fraction zeroed); the vertical axis keeps the fraction (`clamp_weights = false`) and the
/// caller clamps the two row indices instead.
fn taps(n_in: usize, n_out: usize, clamp_weights: bool) -> Vec<Tap> {
    let inv = n_out as f64 / n_in as f64;
    let scale = 1.0 / inv;
    (0..n_out)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let fl = f.floor();
            let mut i0 = fl as isize;
            let mut frac = f - fl;
            if clamp_weights {
                if i0 < 0 {
                    i0 = 0;
                    frac = 0.0;
                }
                if i0 >= n_in as isize - 1 {
                    i0 = n_in as isize - 1;
                    frac = 0.0;
                }
            }
            let (w0, w1) = weights(frac);
            Tap { i0, w0, w1 }
        })
        .collect()
}

/// Horizontal pass of one source row into `out` (`3 * out_w` values): `t = a0 * p[sx] + a1 *
/// p[sx + 1]` per channel, in i32 (OpenCV `HResizeLinear` with fixed-point weights).
fn hresize_row(src_row: &[u8], xtaps: &[XTap], out: &mut [i32]) {
    for (tap, o) in xtaps.iter().zip(out.chunks_exact_mut(3)) {
        let p0 = &src_row[tap.o0..tap.o0 + 3];
        let p1 = &src_row[tap.o1..tap.o1 + 3];
        o[0] = tap.w0 * i32::from(p0[0]) + tap.w1 * i32::from(p1[0]);
        o[1] = tap.w0 * i32::from(p0[1]) + tap.w1 * i32::from(p1[1]);
        o[2] = tap.w0 * i32::from(p0[2]) + tap.w1 * i32::from(p1[2]);
    }
}

/// A horizontal tap with the byte offsets of its two source pixels in a BGR row.
#[derive(Debug, Clone, Copy)]
struct XTap {
    o0: usize,
    o1: usize,
    w0: i32,
    w1: i32,
}

/// `cv2.resize(src, (out_w, out_h), interpolation=cv2.INTER_LINEAR)`, bit-exact on x86-64
/// OpenCV 4.5.5 / 5.1 (fixtures `preprocess/resize_linear.npz`).
///
/// The same size is a copy. OpenCV's switch to a 2x2 average for exact 2x downscales needs no
/// special case: these weights give the same values. Vertical combination uses the formula of
/// OpenCV's SIMD `VResizeLinearVec_32s8u`, which the x86 builds use for every element:
/// `((((t0 >> 4) * b0) >> 16) + (((t1 >> 4) * b1) >> 16) + 2) >> 2`.
///
/// An empty output gives an empty image; an empty source gives an output filled with 0
/// (OpenCV would raise).
pub fn resize_linear(src: &BgrImage, out_h: usize, out_w: usize) -> BgrImage {
    if src.height == out_h && src.width == out_w {
        return src.clone();
    }
    if out_h == 0 || out_w == 0 || src.height == 0 || src.width == 0 {
        return BgrImage::filled(out_h, out_w, 0);
    }
    if src.height == 2 * out_h && src.width == 2 * out_w {
        // OpenCV also special-cases this scale (its INTER_AREA 2x2 path); the generic weights
        // give the same values, this is only faster (the Argoverse 1200x1920 -> 600x960 case).
        return resize_half(src);
    }
    resize_linear_generic(src, out_h, out_w)
}

/// Exact 2x downscale in both axes: `(p00 + p01 + p10 + p11 + 2) >> 2` per channel (OpenCV's
/// `resizeAreaFast` for a scale of exactly 2, which `cv::resize` picks for INTER_LINEAR too).
fn resize_half(src: &BgrImage) -> BgrImage {
    let (out_h, out_w) = (src.height / 2, src.width / 2);
    let row_in = src.width * 3;
    let mut out = vec![0u8; out_h * out_w * 3];
    for (pair, out_row) in src
        .data
        .chunks_exact(2 * row_in)
        .zip(out.chunks_exact_mut(out_w * 3))
    {
        let (r0, r1) = pair.split_at(row_in);
        for ((o, a), b) in out_row
            .chunks_exact_mut(3)
            .zip(r0.chunks_exact(6))
            .zip(r1.chunks_exact(6))
        {
            for c in 0..3 {
                let sum =
                    u16::from(a[c]) + u16::from(a[c + 3]) + u16::from(b[c]) + u16::from(b[c + 3]);
                o[c] = ((sum + 2) >> 2) as u8;
            }
        }
    }
    BgrImage {
        height: out_h,
        width: out_w,
        data: out,
    }
}

/// The general fixed-point path of [`resize_linear`] (any sizes > 0).
fn resize_linear_generic(src: &BgrImage, out_h: usize, out_w: usize) -> BgrImage {
    let (h_in, w_in) = (src.height, src.width);
    let xtaps: Vec<XTap> = taps(w_in, out_w, true)
        .into_iter()
        .map(|t| {
            let x0 = t.i0 as usize; // clamped to [0, w_in - 1] by `taps(.., true)`
            let x1 = (x0 + 1).min(w_in - 1); // its weight is 0 when clamped
            XTap {
                o0: x0 * 3,
                o1: x1 * 3,
                w0: t.w0,
                w1: t.w1,
            }
        })
        .collect();
    let ytaps = taps(h_in, out_h, false);
    let row_len = out_w * 3;
    let src_row = |y: usize| &src.data[y * w_in * 3..(y + 1) * w_in * 3];

    let mut out = vec![0u8; out_h * row_len];
    // Two cached horizontally-resized rows, tagged with their source row (OpenCV keeps a ring of
    // them too); consecutive output rows mostly share one or both.
    let mut rows: [(usize, Vec<i32>); 2] = [
        (usize::MAX, vec![0; row_len]),
        (usize::MAX, vec![0; row_len]),
    ];
    for (tap, out_row) in ytaps.iter().zip(out.chunks_exact_mut(row_len)) {
        let clamp = |i: isize| i.clamp(0, h_in as isize - 1) as usize;
        let (y0, y1) = (clamp(tap.i0), clamp(tap.i0 + 1));
        for (slot, y) in [(0usize, y0), (1usize, y1)] {
            if rows[slot].0 == y {
                continue;
            }
            let other = 1 - slot;
            if rows[other].0 == y {
                // Reuse the other slot's row (the usual step: the old bottom row becomes the top).
                let (a, b) = rows.split_at_mut(1);
                let (dst, from) = if slot == 0 {
                    (&mut a[0], &b[0])
                } else {
                    (&mut b[0], &a[0])
                };
                dst.1.copy_from_slice(&from.1);
                dst.0 = y;
            } else {
                hresize_row(src_row(y), &xtaps, &mut rows[slot].1);
                rows[slot].0 = y;
            }
        }
        let (b0, b1) = (tap.w0, tap.w1);
        for ((o, &t0), &t1) in out_row.iter_mut().zip(&rows[0].1).zip(&rows[1].1) {
            let v = ((((t0 >> 4) * b0) >> 16) + (((t1 >> 4) * b1) >> 16) + 2) >> 2;
            *o = v.clamp(0, 255) as u8;
        }
    }
    BgrImage {
        height: out_h,
        width: out_w,
        data: out,
    }
}

// ---------------------------------------------------------------------------------------------
// YOLOX letterbox and the plain resize
// ---------------------------------------------------------------------------------------------

/// Writes `img` (HWC u8) as CHW f32 into the top-left corner of a `3 x canvas_h x canvas_w`
/// buffer; the rest is left as it is.
fn write_chw(img: &BgrImage, out: &mut [f32], canvas_h: usize, canvas_w: usize) {
    let plane = canvas_h * canvas_w;
    let (rows, cols) = (img.height.min(canvas_h), img.width.min(canvas_w));
    if rows == 0 || cols == 0 {
        return;
    }
    for (c, out_plane) in out.chunks_exact_mut(plane).take(3).enumerate() {
        for (src_row, out_row) in img
            .data
            .chunks_exact(img.width * 3)
            .zip(out_plane.chunks_exact_mut(canvas_w))
            .take(rows)
        {
            for (o, px) in out_row[..cols].iter_mut().zip(src_row.chunks_exact(3)) {
                *o = f32::from(px[c]);
            }
        }
    }
}

/// The resized size and ratio of the YOLOX letterbox: `r = min(H / h, W / w)` in f64 and
/// `(int(h * r), int(w * r))`, truncated (not rounded: `220 * (960 / 220)` is 959.999... and gives
/// 959, as upstream). Returns `((new_h, new_w), r)`; the size is capped at the canvas.
pub fn letterbox_size(
    h: usize,
    w: usize,
    canvas_h: usize,
    canvas_w: usize,
) -> ((usize, usize), f64) {
    let r = (canvas_h as f64 / h as f64).min(canvas_w as f64 / w as f64);
    // `as usize` truncates toward zero like Python's int() (and saturates NaN / inf).
    let new_h = ((h as f64 * r) as usize).min(canvas_h);
    let new_w = ((w as f64 * r) as usize).min(canvas_w);
    ((new_h, new_w), r)
}

/// YOLOX `preproc(img, (canvas_h, canvas_w))` (`yolox/data/data_augment.py`, identical in
/// StreamYOLO `exps/data/data_augment_flip.py`): resize by `r` with [`letterbox_size`] and
/// [`resize_linear`], paste at the top-left of a canvas filled with 114, HWC -> CHW, float32.
/// BGR order is kept, no mean/std, no /255.
///
/// Returns the `3 * canvas_h * canvas_w` CHW values and `r` (to map boxes back: divide by `r`).
/// An image too thin to survive the resize (`new_h` or `new_w` = 0) gives a canvas of pad only.
pub fn letterbox(img: &BgrImage, canvas_h: usize, canvas_w: usize) -> (Vec<f32>, f64) {
    let mut out = vec![f32::from(PAD_VALUE); 3 * canvas_h * canvas_w];
    if img.height == 0 || img.width == 0 {
        return (out, 0.0);
    }
    let ((new_h, new_w), r) = letterbox_size(img.height, img.width, canvas_h, canvas_w);
    if new_h > 0 && new_w > 0 {
        let resized = resize_linear(img, new_h, new_w);
        write_chw(&resized, &mut out, canvas_h, canvas_w);
    }
    (out, r)
}

/// StreamYOLO's real-time script (`sAP/streamyolo/streamyolo_det.py`): `cv2.resize(frame, (W, H),
/// INTER_LINEAR)` with no padding and no aspect preservation, then CHW; returned as float32
/// (`3 * out_h * out_w` values, BGR, 0..255). The script keeps uint8 and casts to fp16 on the
/// GPU, which is exact for these integers.
pub fn plain_resize_chw(img: &BgrImage, out_h: usize, out_w: usize) -> Vec<f32> {
    resize_linear(img, out_h, out_w).to_chw_f32()
}

// ---------------------------------------------------------------------------------------------
// PyTorch bilinear, frame difference, multi-scale
// ---------------------------------------------------------------------------------------------

/// Per output index: the two source indices and their float32 weights, as PyTorch's CPU
/// `compute_indices_weights_linear` (aten/src/ATen/native/cpu/UpSampleKernel.cpp) with
/// `align_corners = False` and no explicit scale factor: `scale = (float)in / out`,
/// `src = max(scale * (d + 0.5) - 0.5, 0)` in float32, `i0 = (int)src`, `l1 = src - i0`,
/// `l0 = 1 - l1`, `i1 = i0 + (i0 < in - 1)`.
fn torch_linear_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32, f32)> {
    let scale = n_in as f32 / n_out as f32;
    (0..n_out)
        .map(|d| {
            let s = scale * (d as f32 + 0.5) - 0.5;
            let s = if s < 0.0 { 0.0 } else { s };
            let i0 = (s as usize).min(n_in - 1);
            let l1 = (s - i0 as f32).clamp(0.0, 1.0);
            let l0 = 1.0 - l1;
            let i1 = if i0 < n_in - 1 { i0 + 1 } else { i0 };
            (i0, i1, l0, l1)
        })
        .collect()
}

/// `F.interpolate(x[None], size=(out_h, out_w), mode="bilinear", align_corners=False,
/// antialias=False)[0]` on a contiguous CHW float32 tensor `src` of `c * h * w` values; returns
/// `c * out_h * out_w` values.
///
/// Arithmetic order follows PyTorch's CPU kernel (float32 throughout): each of the two source
/// rows is interpolated along x (`v0 * l0x + v1 * l1x`), then the two results along y
/// (`r0 * l0y + r1 * l1y`). Matches torch 2.x within about 1 ulp.
///
/// Errors when `src.len() != c * h * w` or an input dimension is 0 while the output is not.
pub fn resize_bilinear_chw_f32(
    src: &[f32],
    c: usize,
    h: usize,
    w: usize,
    out_h: usize,
    out_w: usize,
) -> Result<Vec<f32>, DataError> {
    if src.len() != c * h * w {
        return Err(DataError::invalid(
            "resize_bilinear_chw_f32",
            format!("{c}x{h}x{w} needs {} values, got {}", c * h * w, src.len()),
        ));
    }
    if out_h == 0 || out_w == 0 || c == 0 {
        return Ok(Vec::new());
    }
    if h == 0 || w == 0 {
        return Err(DataError::invalid(
            "resize_bilinear_chw_f32",
            format!("cannot resize an empty {h}x{w} input to {out_h}x{out_w}"),
        ));
    }
    let xt = torch_linear_taps(w, out_w);
    let yt = torch_linear_taps(h, out_h);
    let mut out = vec![0f32; c * out_h * out_w];
    for (plane_in, plane_out) in src
        .chunks_exact(h * w)
        .zip(out.chunks_exact_mut(out_h * out_w))
    {
        for (&(y0, y1, l0y, l1y), row_out) in yt.iter().zip(plane_out.chunks_exact_mut(out_w)) {
            let r0 = &plane_in[y0 * w..(y0 + 1) * w];
            let r1 = &plane_in[y1 * w..(y1 + 1) * w];
            for (&(x0, x1, l0x, l1x), o) in xt.iter().zip(row_out.iter_mut()) {
                let a = r0[x0] * l0x + r0[x1] * l1x;
                let b = r1[x0] * l0x + r1[x1] * l1x;
                *o = a * l0y + b * l1y;
            }
        }
    }
    Ok(out)
}

/// The frame difference fed to the speed router: `cur - prev` element-wise in float32 (both CHW
/// letterboxed frames of the same shape). Errors on a length mismatch.
pub fn frame_difference(cur: &[f32], prev: &[f32]) -> Result<Vec<f32>, DataError> {
    if cur.len() != prev.len() {
        return Err(DataError::invalid(
            "frame_difference",
            format!(
                "frames differ in size: {} vs {} values",
                cur.len(),
                prev.len()
            ),
        ));
    }
    Ok(cur.iter().zip(prev).map(|(a, b)| a - b).collect())
}

/// Multi-scale training size for a draw `s` (SPEC §5.7; upstream draws s ~ U{50..70}):
/// `(16 * floor(0.625 * s), 16 * s)` as (height, width), e.g. `s = 60 -> (592, 960)`.
/// Computed in integers (`floor(5 s / 8)`), which equals the float formula for every `s`.
pub fn multiscale_size(s: u32) -> (u32, u32) {
    (16 * (5 * s / 8), 16 * s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_with_clear_errors() {
        assert_eq!(parse_hw("600x960"), Ok((600, 960)));
        assert_eq!(parse_hw(" 64 X 96 "), Ok((64, 96)));
        for (bad, says) in [
            ("600", "HEIGHTxWIDTH"),
            ("0x96", "above zero"),
            ("64x", "width"),
            ("ax96", "height"),
        ] {
            let e = parse_hw(bad).expect_err(bad);
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    fn ramp(h: usize, w: usize) -> BgrImage {
        let data = (0..h * w * 3).map(|i| (i * 7 % 256) as u8).collect();
        BgrImage {
            height: h,
            width: w,
            data,
        }
    }

    #[test]
    fn new_checks_length() {
        assert!(BgrImage::new(2, 3, vec![0; 18]).is_ok());
        assert!(BgrImage::new(2, 3, vec![0; 17]).is_err());
    }

    #[test]
    fn same_size_is_copy_and_2x_is_2x2_average() {
        let img = ramp(6, 8);
        assert_eq!(resize_linear(&img, 6, 8), img);
        let half = resize_linear(&img, 3, 4);
        for y in 0..3 {
            for x in 0..4 {
                for c in 0..3 {
                    let p = |yy: usize, xx: usize| u32::from(img.data[(yy * 8 + xx) * 3 + c]);
                    let avg = (p(2 * y, 2 * x)
                        + p(2 * y, 2 * x + 1)
                        + p(2 * y + 1, 2 * x)
                        + p(2 * y + 1, 2 * x + 1)
                        + 2)
                        >> 2;
                    assert_eq!(
                        u32::from(half.data[(y * 4 + x) * 3 + c]),
                        avg,
                        "({y},{x},{c})"
                    );
                }
            }
        }
    }

    #[test]
    fn half_fast_path_equals_generic_weights() {
        let mut seed = 12345u32;
        let data: Vec<u8> = (0..40 * 66 * 3)
            .map(|_| {
                seed = seed.wrapping_mul(1_103_515_245).wrapping_add(12345);
                (seed >> 16) as u8
            })
            .collect();
        let img = BgrImage::new(40, 66, data).expect("valid");
        let fast = resize_linear(&img, 20, 33);
        assert_eq!(fast, resize_half(&img));
        assert_eq!(fast, resize_linear_generic(&img, 20, 33));
    }

    #[test]
    fn constant_image_stays_constant() {
        for v in [0u8, 1, 114, 254, 255] {
            let img = BgrImage::filled(7, 5, v);
            for (h, w) in [(13, 9), (3, 2), (1, 1), (20, 3)] {
                let r = resize_linear(&img, h, w);
                assert!(r.data.iter().all(|&p| p == v), "value {v} to {h}x{w}");
            }
        }
    }

    #[test]
    fn letterbox_truncates_like_python_int() {
        // 220 * (960 / 220) = 959.999... in f64 (the fixture's case D).
        let ((h, w), r) = letterbox_size(110, 220, 600, 960);
        assert_eq!((h, w), (479, 959));
        assert_eq!(r, 960f64 / 220f64);
        assert_eq!(letterbox_size(1200, 1920, 600, 960), ((600, 960), 0.5));
    }

    #[test]
    fn letterbox_pads_with_114_top_left() {
        let img = BgrImage::filled(10, 20, 7);
        let (chw, r) = letterbox(&img, 16, 16);
        assert_eq!(r, 0.8);
        // resized to 8 x 16: rows 0..8 are 7, rows 8..16 are pad, in every plane.
        for c in 0..3 {
            for y in 0..16 {
                let want = if y < 8 { 7.0 } else { 114.0 };
                assert!(chw[c * 256 + y * 16..c * 256 + y * 16 + 16]
                    .iter()
                    .all(|&v| v == want));
            }
        }
    }

    #[test]
    fn chw_keeps_bgr_planes() {
        let img = BgrImage::new(1, 2, vec![1, 2, 3, 4, 5, 6]).expect("valid");
        assert_eq!(img.to_chw_f32(), vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
    }

    #[test]
    fn bilinear_identity_and_constant() {
        let src: Vec<f32> = (0..2 * 5 * 7).map(|i| i as f32 * 0.5).collect();
        assert_eq!(
            resize_bilinear_chw_f32(&src, 2, 5, 7, 5, 7).expect("ok"),
            src
        );
        let k = vec![3.25f32; 3 * 9 * 4];
        let out = resize_bilinear_chw_f32(&k, 3, 9, 4, 4, 11).expect("ok");
        assert!(out.iter().all(|&v| v == 3.25));
        assert!(resize_bilinear_chw_f32(&k, 3, 9, 5, 4, 11).is_err());
    }

    #[test]
    fn bilinear_2x_down_is_average() {
        // in 2 -> out 1: src = 2 * 0.5 - 0.5 = 0.5, so the mean of the two.
        let out = resize_bilinear_chw_f32(&[1.0, 3.0, 5.0, 7.0], 1, 2, 2, 1, 1).expect("ok");
        assert_eq!(out, vec![4.0]);
    }

    #[test]
    fn multiscale_matches_float_formula() {
        assert_eq!(multiscale_size(60), (592, 960));
        for s in 0..=200u32 {
            let want = 16 * (0.625 * f64::from(s)).floor() as u32;
            assert_eq!(multiscale_size(s), (want, 16 * s));
        }
    }

    #[test]
    fn frame_difference_checks_shape() {
        assert_eq!(
            frame_difference(&[3.0, 1.0], &[1.0, 4.0]).expect("ok"),
            vec![2.0, -3.0]
        );
        assert!(frame_difference(&[1.0], &[1.0, 2.0]).is_err());
    }

    #[test]
    fn decode_rejects_garbage_and_truncation() {
        assert!(decode_bytes(b"not an image", "x").is_err());
        assert!(decode_bytes(&[], "empty").is_err());
        // A truncated PNG / JPEG header.
        assert!(decode_bytes(
            &[0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a, 0, 0],
            "t.png"
        )
        .is_err());
        assert!(decode_bytes(&[0xff, 0xd8, 0xff, 0xe0, 0, 16], "t.jpg").is_err());
    }

    #[test]
    fn decode_png_roundtrip_is_bgr() {
        // Encode a tiny RGB PNG with the image crate and check the channel swap.
        let rgb = image::RgbImage::from_raw(2, 1, vec![10, 20, 30, 40, 50, 60]).expect("size");
        let mut buf = Vec::new();
        rgb.write_to(&mut Cursor::new(&mut buf), image::ImageFormat::Png)
            .expect("encode");
        let img = decode_bytes(&buf, "mem.png").expect("decode");
        assert_eq!((img.height, img.width), (1, 2));
        assert_eq!(img.data, vec![30, 20, 10, 60, 50, 40]);
        // Every truncation inside the data is an error, not a panic (only the final 12-byte IEND
        // chunk may be missing: the png crate, like libpng, stops after the last IDAT).
        for n in 0..buf.len() - 12 {
            assert!(decode_bytes(&buf[..n], "cut.png").is_err(), "cut at {n}");
        }
    }

    /// A JPEG with an EXIF orientation of 6 ("rotate 90° clockwise to display") comes out rotated,
    /// the same way through every JPEG backend that is built in.
    #[test]
    fn exif_orientation_is_applied_by_every_backend() {
        let (w, h) = (24usize, 16usize);
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| [(i % w * 10) as u8, (i / w * 15) as u8, 128])
            .collect();
        let mut plain = Vec::new();
        crate::synth::jpeg::encode_rgb(&rgb, w, h, 90, &mut plain);
        // APP1 "Exif\0\0", little-endian TIFF, one IFD entry: Orientation (0x0112) SHORT 1 = 6.
        let mut exif = b"Exif\0\0II*\0\x08\0\0\0\x01\0\x12\x01\x03\0\x01\0\0\0\x06\0\0\0".to_vec();
        exif.extend_from_slice(&[0, 0, 0, 0]);
        let mut rotated = plain[..2].to_vec();
        rotated.extend_from_slice(&[0xFF, 0xE1]);
        rotated.extend_from_slice(&u16::try_from(exif.len() + 2).expect("len").to_be_bytes());
        rotated.extend_from_slice(&exif);
        rotated.extend_from_slice(&plain[2..]);
        let mut backends = vec![JpegBackend::JpegDecoder, JpegBackend::Zune];
        if JpegBackend::TURBOJPEG_AVAILABLE {
            backends.push(JpegBackend::TurboJpeg);
        }
        for b in backends {
            let up = decode_bytes_with(&plain, "plain.jpg", b).expect("plain");
            let r = decode_bytes_with(&rotated, "rotated.jpg", b).expect("rotated");
            assert_eq!((r.height, r.width), (w, h), "{b:?}");
            // Rotating 90° clockwise: output (y, x) is input (h - 1 - x, y).
            for y in 0..r.height {
                for x in 0..r.width {
                    let o = (y * r.width + x) * 3;
                    let i = ((h - 1 - x) * w + y) * 3;
                    assert_eq!(r.data[o..o + 3], up.data[i..i + 3], "{b:?} at ({y}, {x})");
                }
            }
        }
    }
}
