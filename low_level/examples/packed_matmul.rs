//! `cargo run --release -p low_level --example packed_matmul`: candle's matmul against the
//! packed-weight inference kernel (`low_level::packed`) on the small preset's shapes
//! (suffix: 51 rows, prefix: 144, vision: 128), as microseconds and GFLOP/s per call. Set
//! `RAYON_NUM_THREADS=1` for one core.

use candle_core::{Device, Tensor};
use low_level::packed::PackedWeight;

fn main() -> Result<(), low_level::Error> {
    let dev = Device::Cpu;
    if !low_level::packed::available() {
        println!("this CPU has no AVX-512: the packed kernel is not used here");
        return Ok(());
    }
    let shapes = [
        (51, 128, 512),
        (51, 512, 128),
        (51, 128, 256),
        (51, 128, 32),
        (144, 256, 1024),
        (144, 1024, 256),
        (128, 128, 512),
    ];
    println!("m x k x n: candle us (GFLOP/s) | packed us (GFLOP/s)");
    for (m, k, n) in shapes {
        let x = Tensor::randn(0f32, 1., (m, k), &dev)?;
        let w = Tensor::randn(0f32, 1., (n, k), &dev)?;
        let packed = PackedWeight::new(&w, None)?
            .ok_or_else(|| low_level::Error::Input("packing failed".into()))?;
        let wt = w.t()?;
        let reps = 2000;
        let time = |f: &dyn Fn() -> Result<(), low_level::Error>| {
            for _ in 0..50 {
                f()?;
            }
            let t = std::time::Instant::now();
            for _ in 0..reps {
                f()?;
            }
            Ok::<f64, low_level::Error>(t.elapsed().as_secs_f64() / reps as f64)
        };
        let candle = time(&|| {
            x.matmul(&wt)?;
            Ok(())
        })?;
        let ours = time(&|| {
            packed.forward(&x)?;
            Ok(())
        })?;
        let gf = |dt: f64| 2.0 * (m * k * n) as f64 / dt / 1e9;
        println!(
            "{m} x {k} x {n}: {:.1} ({:.0}) | {:.1} ({:.0})",
            candle * 1e6,
            gf(candle),
            ours * 1e6,
            gf(ours)
        );
    }
    Ok(())
}
