// The launcher links libtorch through the learner crate (its `experiment` feature) without
// depending on tch itself, so it gets no DEP_TCH_* variable: find the wheel's libtorch as
// scripts/setup.sh installs it, for the binary's rpath.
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
