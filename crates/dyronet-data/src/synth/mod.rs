//! The synthetic driving world: a plain-Rust renderer that writes the Argoverse-HD layout.
pub mod jpeg;
pub mod raster;
pub mod rng;
