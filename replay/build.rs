// Replay itself never calls libtorch, but a whole-workspace build unifies `common`'s `nn`
// feature into it; then the binary links libtorch and needs to find it at run time.
// (`cargo build -p replay` builds it without libtorch, as the container image does.)
fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let dir = std::env::var("LIBTORCH")
        .map(|d| format!("{d}/lib"))
        .ok()
        .or_else(|| {
            let out = std::process::Command::new("python3")
                .args([
                    "-c",
                    "import os, torch; print(os.path.join(os.path.dirname(torch.__file__), 'lib'))",
                ])
                .output()
                .ok()?;
            out.status
                .success()
                .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
        });
    if let Some(dir) = dir {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
