//! A fast baseline JPEG encoder (JFIF, YCbCr 4:2:0, per-image optimal Huffman tables).
//!
//! The `image` crate's encoder needs ~14 ms for a 960x600 frame; this one does the same frame in a
//! few milliseconds, which is what lets `dyronet data synth` stay above 100 frames/s on two cores.
//! The forward DCT is the scaled Arai-Agui-Nakajima factorisation with its output scale folded
//! into the quantisation divisors; entropy coding is two-pass (collect symbols, build
//! length-limited Huffman codes per JPEG Annex K.2, emit).

/// The example luminance quantisation table of ITU-T T.81 Annex K, natural (row-major) order.
const LUMA_Q: [u16; 64] = [
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
    14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113,
    92, 49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99,
];

/// The example chrominance quantisation table of Annex K, natural order.
const CHROMA_Q: [u16; 64] = [
    17, 18, 24, 47, 99, 99, 99, 99, 18, 21, 26, 66, 99, 99, 99, 99, 24, 26, 56, 99, 99, 99, 99, 99,
    47, 66, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99,
    99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99,
];

/// `zigzag()[k]` is the natural index of the k-th coefficient in zig-zag order.
fn zigzag() -> [usize; 64] {
    let mut zz = [0usize; 64];
    let mut k = 0;
    for s in 0..15usize {
        let lo = s.saturating_sub(7);
        let hi = s.min(7);
        if s % 2 == 1 {
            for r in lo..=hi {
                zz[k] = r * 8 + (s - r);
                k += 1;
            }
        } else {
            for r in (lo..=hi).rev() {
                zz[k] = r * 8 + (s - r);
                k += 1;
            }
        }
    }
    zz
}

/// Scale a base table for `quality` (1..=100) the way libjpeg does.
fn scaled_table(base: &[u16; 64], quality: u8) -> [u8; 64] {
    let q = quality.clamp(1, 100) as u32;
    let scale = if q < 50 { 5000 / q } else { 200 - 2 * q };
    let mut t = [0u8; 64];
    for (o, &b) in t.iter_mut().zip(base) {
        *o = ((b as u32 * scale + 50) / 100).clamp(1, 255) as u8;
    }
    t
}

/// One-dimensional scaled AAN forward DCT of 8 values.
#[inline(always)]
fn fdct8(d: [f32; 8]) -> [f32; 8] {
    let t0 = d[0] + d[7];
    let t7 = d[0] - d[7];
    let t1 = d[1] + d[6];
    let t6 = d[1] - d[6];
    let t2 = d[2] + d[5];
    let t5 = d[2] - d[5];
    let t3 = d[3] + d[4];
    let t4 = d[3] - d[4];
    // Even part.
    let t10 = t0 + t3;
    let t13 = t0 - t3;
    let t11 = t1 + t2;
    let t12 = t1 - t2;
    let z1 = (t12 + t13) * 0.707_106_77;
    // Odd part.
    let o10 = t4 + t5;
    let o11 = t5 + t6;
    let o12 = t6 + t7;
    let z5 = (o10 - o12) * 0.382_683_43;
    let z2 = 0.541_196_1 * o10 + z5;
    let z4 = 1.306_563 * o12 + z5;
    let z3 = o11 * 0.707_106_77;
    let z11 = t7 + z3;
    let z13 = t7 - z3;
    [
        t10 + t11,
        z11 + z4,
        t13 + z1,
        z13 - z2,
        t10 - t11,
        z13 + z2,
        t13 - z1,
        z11 - z4,
    ]
}

/// Reciprocal divisors (natural order) that turn AAN outputs into quantised coefficients.
fn reciprocal_divisors(q: &[u8; 64]) -> [f32; 64] {
    const AAN: [f64; 8] = [
        1.0,
        1.387_039_845,
        1.306_562_965,
        1.175_875_602,
        1.0,
        0.785_694_958,
        0.541_196_100,
        0.275_899_379,
    ];
    let mut r = [0f32; 64];
    for u in 0..8 {
        for v in 0..8 {
            r[u * 8 + v] = (1.0 / (q[u * 8 + v] as f64 * AAN[u] * AAN[v] * 8.0)) as f32;
        }
    }
    r
}

/// Number of bits needed for |v| (the JPEG "size" category).
#[inline]
fn bit_size(v: i32) -> u32 {
    32 - v.unsigned_abs().leading_zeros()
}

/// One entropy-coded item: table (2 bits), symbol (8), extra length (5), extra bits (16).
#[inline]
fn pack(table: u32, sym: u32, len: u32, bits: u32) -> u64 {
    (table as u64) << 40 | (sym as u64) << 32 | (len as u64) << 16 | bits as u64
}

struct Symbols {
    items: Vec<u64>,
    freq: [[u32; 257]; 4],
}

impl Symbols {
    #[inline]
    fn push(&mut self, table: usize, sym: u32, len: u32, bits: u32) {
        self.freq[table][sym as usize] += 1;
        self.items.push(pack(table as u32, sym, len, bits));
    }

    /// Quantise one DCT'd block and record its symbols. `pred` is the component's DC predictor.
    #[inline]
    fn block(
        &mut self,
        d: &[f32; 64],
        recip: &[f32; 64],
        zz: &[usize; 64],
        pred: &mut i32,
        dc_t: usize,
    ) {
        let ac_t = dc_t + 1;
        // Quantise in natural order (vectorisable), then gather in zig-zag order with a mask of
        // the nonzero coefficients so runs of zeros cost nothing.
        let mut qn = [0i32; 64];
        for n in 0..64 {
            let v = d[n] * recip[n];
            // Round half away from zero without a libm call.
            qn[n] = (v + 0.5f32.copysign(v)) as i32;
        }
        let mut c = [0i32; 64];
        let mut mask = 0u64;
        for k in 0..64 {
            c[k] = qn[zz[k]];
            mask |= ((c[k] != 0) as u64) << k;
        }
        let diff = c[0] - *pred;
        *pred = c[0];
        let s = bit_size(diff);
        let extra = if diff < 0 { diff - 1 } else { diff } as u32 & ((1u32 << s) - 1);
        self.push(dc_t, s, s, extra);
        let mut m = mask & !1;
        let mut last = 0usize;
        while m != 0 {
            let k = m.trailing_zeros() as usize;
            let mut run = (k - last - 1) as u32;
            while run > 15 {
                self.push(ac_t, 0xF0, 0, 0);
                run -= 16;
            }
            let v = c[k];
            let s = bit_size(v);
            let extra = if v < 0 { v - 1 } else { v } as u32 & ((1u32 << s) - 1);
            self.push(ac_t, (run << 4) | s, s, extra);
            last = k;
            m &= m - 1;
        }
        if last != 63 {
            self.push(ac_t, 0x00, 0, 0);
        }
    }
}

/// A Huffman table: the DHT payload and the code of every symbol.
struct Huffman {
    bits: [u8; 16],
    vals: Vec<u8>,
    code: [u16; 256],
    len: [u8; 256],
}

/// Build a length-limited (16-bit) Huffman code from symbol frequencies (T.81 Annex K.2).
#[allow(clippy::needless_range_loop)]
fn build_huffman(freq_in: &[u32; 257]) -> Huffman {
    let mut freq: [u64; 257] = [0; 257];
    for (f, &x) in freq.iter_mut().zip(freq_in) {
        *f = x as u64;
    }
    freq[256] = 1; // reserved, so no real code is all ones
    let mut codesize = [0usize; 257];
    let mut others = [usize::MAX; 257];
    loop {
        let (mut v1, mut v2) = (usize::MAX, usize::MAX);
        for i in 0..257 {
            if freq[i] > 0 && (v1 == usize::MAX || freq[i] <= freq[v1]) {
                v1 = i;
            }
        }
        for i in 0..257 {
            if freq[i] > 0 && i != v1 && (v2 == usize::MAX || freq[i] <= freq[v2]) {
                v2 = i;
            }
        }
        if v2 == usize::MAX {
            break;
        }
        freq[v1] += freq[v2];
        freq[v2] = 0;
        codesize[v1] += 1;
        let mut a = v1;
        while others[a] != usize::MAX {
            a = others[a];
            codesize[a] += 1;
        }
        others[a] = v2;
        let mut b = v2;
        codesize[b] += 1;
        while others[b] != usize::MAX {
            b = others[b];
            codesize[b] += 1;
        }
    }
    let mut bits = [0usize; 300];
    for &cs in &codesize {
        if cs > 0 {
            bits[cs] += 1;
        }
    }
    let mut i = bits.len() - 1;
    while i > 16 {
        while bits[i] > 0 {
            let mut j = i - 2;
            while bits[j] == 0 {
                j -= 1;
            }
            bits[i] -= 2;
            bits[i - 1] += 1;
            bits[j + 1] += 2;
            bits[j] -= 1;
        }
        i -= 1;
    }
    while bits[i] == 0 {
        i -= 1;
    }
    bits[i] -= 1; // drop the reserved symbol's code
                  // Symbols sorted by code size, then value; the reserved one (longest) is last and dropped.
    let mut syms: Vec<usize> = (0..256).filter(|&s| codesize[s] > 0).collect();
    syms.sort_by_key(|&s| (codesize[s], s));
    let mut out = Huffman {
        bits: [0; 16],
        vals: Vec::with_capacity(syms.len()),
        code: [0; 256],
        len: [0; 256],
    };
    let mut k = 0;
    let mut code = 0u16;
    for l in 1..=16 {
        out.bits[l - 1] = bits[l] as u8;
        for _ in 0..bits[l] {
            let s = syms[k];
            k += 1;
            out.vals.push(s as u8);
            out.code[s] = code;
            out.len[s] = l as u8;
            code = code.wrapping_add(1);
        }
        code <<= 1;
    }
    out
}

struct BitWriter<'a> {
    out: &'a mut Vec<u8>,
    acc: u64,
    n: u32,
}

impl BitWriter<'_> {
    /// Append the low `len` bits of `bits` (`len` <= 32).
    #[inline]
    fn put(&mut self, bits: u32, len: u32) {
        if len == 0 {
            return;
        }
        self.acc = (self.acc << len) | (bits as u64 & ((1u64 << len) - 1));
        self.n += len;
        if self.n >= 32 {
            self.n -= 32;
            let word = (self.acc >> self.n) as u32;
            if !has_ff(word) {
                self.out.extend_from_slice(&word.to_be_bytes());
            } else {
                for b in word.to_be_bytes() {
                    self.out.push(b);
                    if b == 0xFF {
                        self.out.push(0);
                    }
                }
            }
            self.acc &= (1u64 << self.n) - 1;
        }
    }

    fn flush(&mut self) {
        // Pad to a byte with ones, then emit the remaining whole bytes.
        let pad = (8 - self.n % 8) % 8;
        self.acc = (self.acc << pad) | ((1u64 << pad) - 1);
        self.n += pad;
        while self.n >= 8 {
            self.n -= 8;
            let b = (self.acc >> self.n) as u8;
            self.out.push(b);
            if b == 0xFF {
                self.out.push(0);
            }
        }
    }
}

/// Whether any byte of `w` is 0xFF.
#[inline]
fn has_ff(w: u32) -> bool {
    let x = !w;
    x.wrapping_sub(0x0101_0101) & !x & 0x8080_8080 != 0
}

fn marker(out: &mut Vec<u8>, m: u8, payload: &[u8]) {
    out.extend_from_slice(&[0xFF, m]);
    out.extend_from_slice(&((payload.len() + 2) as u16).to_be_bytes());
    out.extend_from_slice(payload);
}

/// Encode a packed RGB8 image (`3 * w * h` bytes) as a baseline JPEG, appending to `out`.
///
/// `w` and `h` must be in `1..=65535`; `quality` is libjpeg's 1..=100 scale.
pub fn encode_rgb(rgb: &[u8], w: usize, h: usize, quality: u8, out: &mut Vec<u8>) {
    debug_assert_eq!(rgb.len(), 3 * w * h);
    let zz = zigzag();
    let ql = scaled_table(&LUMA_Q, quality);
    let qc = scaled_table(&CHROMA_Q, quality);
    let rl = reciprocal_divisors(&ql);
    let rc = reciprocal_divisors(&qc);
    let (mw, mh) = (w.div_ceil(16), h.div_ceil(16));
    let mut sy = Symbols {
        items: Vec::with_capacity(mw * mh * 6 * 12),
        freq: [[0; 257]; 4],
    };
    let mut preds = [0i32; 3];
    // Planes of one MCU row: Y 16 rows, Cb/Cr 8 rows (level-shifted).
    let yw = mw * 16;
    let cw = mw * 8;
    let mut yp = vec![0f32; yw * 16];
    let mut cbp = vec![0f32; cw * 8];
    let mut crp = vec![0f32; cw * 8];
    let mut blk = [0f32; 64];
    for my in 0..mh {
        // Colour conversion with edge replication: Y per pixel, chroma from 2x2 sums.
        for r in 0..16 {
            let sy = (my * 16 + r).min(h - 1);
            let src = &rgb[3 * sy * w..3 * (sy + 1) * w];
            let yrow = &mut yp[r * yw..(r + 1) * yw];
            for (yv, p) in yrow[..w].iter_mut().zip(src.chunks_exact(3)) {
                *yv = 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32 - 128.0;
            }
            let edge = yrow[w - 1];
            yrow[w..].fill(edge);
        }
        for cr_row in 0..8 {
            let y0 = (my * 16 + 2 * cr_row).min(h - 1);
            let y1 = (my * 16 + 2 * cr_row + 1).min(h - 1);
            let (s0, s1) = (
                &rgb[3 * y0 * w..3 * (y0 + 1) * w],
                &rgb[3 * y1 * w..3 * (y1 + 1) * w],
            );
            let cbrow = &mut cbp[cr_row * cw..(cr_row + 1) * cw];
            let crrow = &mut crp[cr_row * cw..(cr_row + 1) * cw];
            for cx in 0..cw {
                let xa = (2 * cx).min(w - 1);
                let xb = (2 * cx + 1).min(w - 1);
                let mut sum = [0u32; 3];
                for (k, v) in sum.iter_mut().enumerate() {
                    *v = s0[3 * xa + k] as u32
                        + s0[3 * xb + k] as u32
                        + s1[3 * xa + k] as u32
                        + s1[3 * xb + k] as u32;
                }
                let (rr, gg, bb) = (
                    sum[0] as f32 * 0.25,
                    sum[1] as f32 * 0.25,
                    sum[2] as f32 * 0.25,
                );
                cbrow[cx] = -0.168_736 * rr - 0.331_264 * gg + 0.5 * bb;
                crrow[cx] = 0.5 * rr - 0.418_688 * gg - 0.081_312 * bb;
            }
        }
        for mx in 0..mw {
            for (by, bx) in [(0, 0), (0, 8), (8, 0), (8, 8)] {
                for r in 0..8 {
                    let src = (by + r) * yw + mx * 16 + bx;
                    blk[r * 8..r * 8 + 8].copy_from_slice(&yp[src..src + 8]);
                }
                dct(&mut blk);
                sy.block(&blk, &rl, &zz, &mut preds[0], 0);
            }
            for (plane, pi) in [(&cbp, 1usize), (&crp, 2)] {
                for r in 0..8 {
                    let src = r * cw + mx * 8;
                    blk[r * 8..r * 8 + 8].copy_from_slice(&plane[src..src + 8]);
                }
                dct(&mut blk);
                sy.block(&blk, &rc, &zz, &mut preds[pi], 2);
            }
        }
    }
    let tables: Vec<Huffman> = sy.freq.iter().map(build_huffman).collect();

    // Headers.
    out.extend_from_slice(&[0xFF, 0xD8]);
    marker(
        out,
        0xE0,
        &[b'J', b'F', b'I', b'F', 0, 1, 1, 0, 0, 1, 0, 1, 0, 0],
    );
    let mut dqt = Vec::with_capacity(130);
    for (id, q) in [(0u8, &ql), (1, &qc)] {
        dqt.push(id);
        dqt.extend(zz.iter().map(|&n| q[n]));
    }
    marker(out, 0xDB, &dqt);
    let (hb, wb) = ((h as u16).to_be_bytes(), (w as u16).to_be_bytes());
    marker(
        out,
        0xC0,
        &[
            8, hb[0], hb[1], wb[0], wb[1], 3, 1, 0x22, 0, 2, 0x11, 1, 3, 0x11, 1,
        ],
    );
    let mut dht = Vec::new();
    for (i, t) in tables.iter().enumerate() {
        let class = (i % 2) as u8; // 0 = DC, 1 = AC
        let id = (i / 2) as u8;
        dht.push(class << 4 | id);
        dht.extend_from_slice(&t.bits);
        dht.extend_from_slice(&t.vals);
    }
    marker(out, 0xC4, &dht);
    marker(out, 0xDA, &[3, 1, 0x00, 2, 0x11, 3, 0x11, 0, 63, 0]);
    let mut bw = BitWriter { out, acc: 0, n: 0 };
    for &it in &sy.items {
        let t = &tables[(it >> 40) as usize & 3];
        let sym = (it >> 32) as usize & 0xFF;
        let xl = (it >> 16) as u32 & 0x1F;
        let code = (t.code[sym] as u32) << xl | (it as u32 & 0xFFFF);
        bw.put(code, t.len[sym] as u32 + xl);
    }
    bw.flush();
    out.extend_from_slice(&[0xFF, 0xD9]);
}

/// The 1-D DCT applied to the 8 columns at once: row `k` of the output holds frequency `k` of
/// every column. Written lane-wise so the compiler vectorises it.
#[inline(always)]
fn dct_columns(b: &mut [f32; 64]) {
    let mut out = [0f32; 64];
    for j in 0..8 {
        let o = fdct8([
            b[j],
            b[8 + j],
            b[16 + j],
            b[24 + j],
            b[32 + j],
            b[40 + j],
            b[48 + j],
            b[56 + j],
        ]);
        for (k, v) in o.into_iter().enumerate() {
            out[k * 8 + j] = v;
        }
    }
    *b = out;
}

#[inline(always)]
fn transpose(b: &mut [f32; 64]) {
    for r in 0..8 {
        for c in r + 1..8 {
            b.swap(r * 8 + c, c * 8 + r);
        }
    }
}

#[inline]
fn dct(blk: &mut [f32; 64]) {
    dct_columns(blk);
    transpose(blk);
    dct_columns(blk);
    transpose(blk);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn psnr(a: &[u8], b: &[u8]) -> f64 {
        let mse: f64 = a
            .iter()
            .zip(b)
            .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
            .sum::<f64>()
            / a.len() as f64;
        10.0 * (255.0f64 * 255.0 / mse.max(1e-9)).log10()
    }

    #[test]
    fn zigzag_is_a_permutation_starting_right() {
        let zz = zigzag();
        assert_eq!(&zz[..6], &[0, 1, 8, 16, 9, 2]);
        let mut s = zz.to_vec();
        s.sort_unstable();
        assert_eq!(s, (0..64).collect::<Vec<_>>());
    }

    #[test]
    fn decodes_back_close_to_the_input() {
        for (w, h) in [(37usize, 21usize), (96, 64), (1, 1)] {
            let mut rgb = vec![0u8; 3 * w * h];
            for y in 0..h {
                for x in 0..w {
                    let p = 3 * (y * w + x);
                    rgb[p] = (x * 255 / w.max(2)) as u8;
                    rgb[p + 1] = (y * 255 / h.max(2)) as u8;
                    rgb[p + 2] = if (x / 8 + y / 8) % 2 == 0 { 200 } else { 60 };
                }
            }
            let mut out = Vec::new();
            encode_rgb(&rgb, w, h, 90, &mut out);
            let img = image::load_from_memory_with_format(&out, image::ImageFormat::Jpeg)
                .expect("decodes")
                .to_rgb8();
            assert_eq!((img.width() as usize, img.height() as usize), (w, h));
            let p = psnr(&rgb, img.as_raw());
            assert!(p > 24.0, "{w}x{h}: PSNR {p:.1} dB");
        }
    }
}
