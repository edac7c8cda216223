#![no_main]
//! See `rstp_proto::fuzz::ros_map`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| rstp_proto::fuzz::ros_map(data));
