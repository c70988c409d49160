//! `ilc-sweep`: the command-line front end of the ILC parameter-sweep engine.

fn main() {
    println!("ilc-sweep {}", env!("CARGO_PKG_VERSION"));
}
