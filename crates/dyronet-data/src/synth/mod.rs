//! The synthetic driving world: a plain-Rust renderer that writes the Argoverse-HD layout.
