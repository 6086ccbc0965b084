#![allow(dead_code)]
mod supervisor;
fn main() {}
