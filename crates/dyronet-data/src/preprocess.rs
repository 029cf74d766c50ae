//! Image decoding and preprocessing with OpenCV / YOLOX semantics (SPEC §5.6).
