//! MPC benchmark (filled in below).
fn main() {}
