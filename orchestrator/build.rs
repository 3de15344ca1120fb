//! MuJoCo is linked dynamically from the folder `scripts/setup.sh` fills; an rpath lets the test
//! binaries find it without LD_LIBRARY_PATH (cargo's `[env]` does not reach the dynamic loader).
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
