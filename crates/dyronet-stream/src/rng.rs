//! numpy-compatible randomness and reductions, so that simulated runs reproduce the sAP toolkit
//! (which calls `np.random.seed(seed)` once and then `np.random.choice(samples)` per draw, and
//! uses `np.mean(samples)` for the dynamic rule) bit for bit.
//!
//! * [`NumpyRandomState`]: MT19937 with numpy's legacy integer seeding (`init_genrand`) and
//!   `RandomState.randint(0, n)` (masked rejection sampling on 32-bit outputs), which is what
//!   `RandomState.choice(a)` uses for a uniform draw.
//! * [`numpy_sum`] / [`numpy_mean`]: numpy's pairwise summation of a contiguous float64 array
//!   (8 accumulators, blocks of 128), which differs from a left-to-right sum in the last bits.

const N: usize = 624;
const M: usize = 397;
const MATRIX_A: u32 = 0x9908_b0df;
const UPPER: u32 = 0x8000_0000;
const LOWER: u32 = 0x7fff_ffff;

/// The Mersenne Twister state of numpy's legacy `np.random.RandomState`.
#[derive(Clone)]
pub struct NumpyRandomState {
    mt: Box<[u32; N]>,
    pos: usize,
}

impl std::fmt::Debug for NumpyRandomState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NumpyRandomState")
            .field("pos", &self.pos)
            .finish_non_exhaustive()
    }
}

impl NumpyRandomState {
    /// `np.random.seed(seed)` / `RandomState(seed)` for an integer seed in `0..2^32`.
    pub fn new(seed: u32) -> Self {
        let mut mt = Box::new([0u32; N]);
        mt[0] = seed;
        for i in 1..N {
            let prev = mt[i - 1];
            mt[i] = 1_812_433_253u32
                .wrapping_mul(prev ^ (prev >> 30))
                .wrapping_add(i as u32);
        }
        Self { mt, pos: N }
    }

    fn regenerate(&mut self) {
        let mt = &mut self.mt;
        for k in 0..N {
            let y = (mt[k] & UPPER) | (mt[(k + 1) % N] & LOWER);
            let mag = if y & 1 == 1 { MATRIX_A } else { 0 };
            mt[k] = mt[(k + M) % N] ^ (y >> 1) ^ mag;
        }
        self.pos = 0;
    }

    /// The next tempered 32-bit output.
    pub fn next_u32(&mut self) -> u32 {
        if self.pos >= N {
            self.regenerate();
        }
        let mut y = self.mt[self.pos];
        self.pos += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^= y >> 18;
        y
    }

    /// `randint(0, n)`: uniform in `0..n`, as numpy's legacy generator draws it (no draw at all
    /// when `n == 1`). `n` must be in `1..=2^32`.
    pub fn randint(&mut self, n: usize) -> usize {
        assert!(
            n >= 1 && (n as u64) <= 1 << 32,
            "randint range {n} outside 1..=2^32"
        );
        let rng = (n - 1) as u32;
        if rng == 0 {
            return 0;
        }
        if rng == u32::MAX {
            return self.next_u32() as usize;
        }
        let mut mask = rng;
        for s in [1, 2, 4, 8, 16] {
            mask |= mask >> s;
        }
        loop {
            let v = self.next_u32() & mask;
            if v <= rng {
                return v as usize;
            }
        }
    }

    /// `choice(values)`: one element drawn uniformly with replacement.
    pub fn choice<T: Copy>(&mut self, values: &[T]) -> Option<T> {
        (!values.is_empty()).then(|| values[self.randint(values.len())])
    }
}

/// numpy's pairwise sum of a contiguous float64 array (`np.sum`, `np.add.reduce`).
pub fn numpy_sum(a: &[f64]) -> f64 {
    const BLOCK: usize = 128;
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for &v in a {
            res += v;
        }
        res
    } else if n <= BLOCK {
        let mut r = [0.0f64; 8];
        r.copy_from_slice(&a[..8]);
        let mut i = 8;
        while i < n - n % 8 {
            for (j, rj) in r.iter_mut().enumerate() {
                *rj += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &v in &a[i..] {
            res += v;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        numpy_sum(&a[..n2]) + numpy_sum(&a[n2..])
    }
}

/// `np.mean` of a float64 array: the pairwise sum divided by the length (NaN when empty).
pub fn numpy_mean(a: &[f64]) -> f64 {
    numpy_sum(a) / a.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mt19937_reference_outputs() {
        // The reference implementation's (mt19937ar.c) first outputs for init_genrand(5489).
        let mut r = NumpyRandomState::new(5489);
        let got: Vec<u32> = (0..3).map(|_| r.next_u32()).collect();
        assert_eq!(got, vec![3_499_211_612, 581_869_302, 3_890_346_734]);
        // The 10000th output of the default-seeded generator (C++ std::mt19937 requirement).
        let mut r = NumpyRandomState::new(5489);
        let mut last = 0;
        for _ in 0..10_000 {
            last = r.next_u32();
        }
        assert_eq!(last, 4_123_659_995);
    }

    #[test]
    fn randint_is_in_range_and_single_value_draws_nothing() {
        let mut r = NumpyRandomState::new(1);
        for n in [2usize, 3, 5, 40, 1000] {
            for _ in 0..200 {
                assert!(r.randint(n) < n);
            }
        }
        let mut a = NumpyRandomState::new(9);
        let mut b = NumpyRandomState::new(9);
        assert_eq!(a.randint(1), 0);
        assert_eq!(a.next_u32(), b.next_u32());
    }

    #[test]
    fn pairwise_sum_differs_from_sequential_like_numpy() {
        // Small arrays: plain left-to-right.
        assert_eq!(numpy_sum(&[0.1, 0.2, 0.3]), 0.1 + 0.2 + 0.3);
        // 9 values: 8 accumulators, then the remainder.
        let a = [1e16, 1.0, -1e16, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        // Left to right: 1e16 + 1 rounds to 1e16, so the sum is 2; numpy's pairwise tree pairs
        // (1e16 + 1) with (-1e16 + 1) and gets 1.
        assert_eq!(a.iter().fold(0.0, |s, v| s + v), 2.0);
        assert_eq!(numpy_sum(&a), 1.0);
        assert!(numpy_mean(&[]).is_nan());
    }
}
