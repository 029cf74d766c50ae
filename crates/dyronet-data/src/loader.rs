//! Parallel prefetching loader with a bounded queue and deterministic order.
