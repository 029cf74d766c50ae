//! Fuzz the checkpoint reader (.pth zip + restricted unpickler, safetensors): arbitrary bytes must
//! give a checkpoint or an error, never a panic, a hang or an unbounded allocation.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = dyronet_ckpt::read_bytes(data, "fuzz");
    // The unpickler on its own, without the zip wrapper.
    let _ = dyronet_ckpt::pickle::load(data);
});
