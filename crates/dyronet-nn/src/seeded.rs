//! Seeded tensors for tests and benchmarks that must not touch libtorch's global generator.
//!
//! libtorch's RNG is process-global and Rust tests run in parallel threads of one process, so
//! `manual_seed` + `rand` gives a test whatever another test left behind. [`Seeded`] is a
//! SplitMix64 stream (Steele, Lea & Flood 2014; Vigna's `splitmix64.c`) owned by its caller.

use dyronet_data::samples::SplitMix64;
use tch::{Kind, Tensor};

/// A SplitMix64 stream (the workspace's one copy, [`SplitMix64`]) and the tensors drawn from it.
#[derive(Debug, Clone)]
pub struct Seeded(SplitMix64);

impl Seeded {
    pub fn new(seed: u64) -> Self {
        Self(SplitMix64::new(seed))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1) (53 bits).
    pub fn uniform(&mut self) -> f64 {
        self.0.next_f64()
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (Box–Muller; the first uniform in (0, 1] so the log is finite).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// A tensor of `shape` and `kind` whose values are `f(self)`, in row-major order.
    pub fn tensor(
        &mut self,
        shape: &[i64],
        kind: Kind,
        mut f: impl FnMut(&mut Self) -> f64,
    ) -> Tensor {
        let n: i64 = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| f(self)).collect();
        Tensor::from_slice(&v).reshape(shape).to_kind(kind)
    }

    /// Standard normal values (like `Tensor::randn`).
    pub fn randn(&mut self, shape: &[i64], kind: Kind) -> Tensor {
        self.tensor(shape, kind, Self::normal)
    }

    /// Uniform values in [0, 1) (like `Tensor::rand`).
    pub fn rand(&mut self, shape: &[i64], kind: Kind) -> Tensor {
        self.tensor(shape, kind, Self::uniform)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference outputs of SplitMix64 from state 0 (Vigna's `splitmix64.c`).
    #[test]
    fn is_the_reference_stream() {
        let mut r = Seeded::new(0);
        let v: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
        assert_eq!(
            v,
            [
                0xE220_A839_7B1D_CDAF,
                0x6E78_9E6A_A1B9_65F4,
                0x06C4_5D18_8009_454F
            ]
        );
    }

    #[test]
    fn tensors_have_the_shape_and_range() {
        let t = Seeded::new(5).rand(&[2, 3], Kind::Float);
        assert_eq!(t.size(), [2, 3]);
        let v = Vec::<f32>::try_from(t.view(-1)).expect("f32");
        assert!(v.iter().all(|x| (0.0..1.0).contains(x)), "{v:?}");
        let a = Seeded::new(5).randn(&[4], Kind::Double);
        assert!(
            a.equal(&Seeded::new(5).randn(&[4], Kind::Double)),
            "same seed, same values"
        );
    }
}
