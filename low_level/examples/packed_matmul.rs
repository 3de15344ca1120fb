//! `cargo run --release -p low_level --example packed_matmul`: candle's matmul against the
//! packed-weight inference kernel (`low_level::cpu::packed`, f32 weights) and the AMX tile kernel
//! (`low_level::cpu::amx`, the same weights in bf16), as microseconds and GFLOP/s per call, on the
//! small preset's shapes (suffix: 51 rows, prefix: 144, vision: 128) and the 3.3B preset's
//! (expert: 51 rows at width 1024, backbone: 560 rows at 2048 and 816 with three cameras,
//! vision: 512 and 768 rows at 1152).
//! Set `RAYON_NUM_THREADS=1` for one core. `-- train`: the small preset's training shapes.
//! `-- stream` (and `-- stream prefix`): the 3.3B expert's (backbone's) products over distinct
//! weights, as a denoising step (the prefix) reads them from memory. `-- product M K N`: one
//! bf16 product on the tile kernel, its weight cached, as rows and tiled at load.
//! `-- attention`: the 3.3B attention products, f32 against the tiles.

use candle_core::{DType, Device, Tensor};
use low_level::cpu::packed::PackedWeight;

fn main() -> Result<(), low_level::Error> {
    let dev = Device::Cpu;
    if !low_level::cpu::packed::available() {
        println!("this CPU has no AVX-512: the packed kernel is not used here");
        return Ok(());
    }
    let amx = low_level::cpu::amx::available();
    // `-- train`: the small preset's training shapes at batch 8 (prefix 8 x 144 rows, vision
    // 8 x 2 x 64, suffix 8 x 51), each layer's forward and its two backward products.
    let train = std::env::args().any(|a| a == "train");
    let train_shapes = [
        (1152, 256, 1024),
        (1152, 1024, 256),
        (1024, 1152, 256),
        (256, 1152, 1024),
        (1152, 256, 256),
        (1024, 128, 512),
        (1024, 512, 128),
        (512, 1024, 128),
        (408, 128, 512),
    ];
    let infer_shapes = [
        (51, 128, 512),
        (51, 512, 128),
        (51, 128, 256),
        (51, 128, 32),
        (144, 256, 1024),
        (144, 1024, 256),
        (128, 128, 512),
        (51, 1024, 4096),
        (51, 4096, 1024),
        (560, 2048, 2048),
        (560, 2048, 16384),
        (560, 16384, 2048),
        (512, 1152, 4304),
        (816, 2048, 256),
        (51, 1024, 256),
        (816, 2048, 2048),
        (816, 2048, 16384),
        (816, 16384, 2048),
        (768, 1152, 4304),
    ];
    // `-- product M K N`: one bf16 product on the tile kernel, its weight cached.
    if std::env::args().nth(1).as_deref() == Some("product") {
        return product(&dev);
    }
    if std::env::args().any(|a| a == "stream") {
        if std::env::args().any(|a| a == "prefix") {
            return stream_prefix(&dev);
        }
        return stream(&dev);
    }
    if std::env::args().any(|a| a == "attention") {
        return attention(&dev);
    }
    let shapes: &[(usize, usize, usize)] = if train { &train_shapes } else { &infer_shapes };
    println!("m x k x n: candle us (GFLOP/s) | packed us (GFLOP/s) | amx bf16 us (GFLOP/s) | amx training product us (GFLOP/s)");
    for &(m, k, n) in shapes {
        let x = Tensor::randn(0f32, 1., (m, k), &dev)?;
        let w = Tensor::randn(0f32, 1., (n, k), &dev)?;
        let wb = w.to_dtype(DType::BF16)?;
        let packed = PackedWeight::new(&w, None)?
            .ok_or_else(|| low_level::Error::Input("packing failed".into()))?;
        let wt = w.t()?;
        // About a quarter of a second per measurement at 100 GFLOP/s.
        let reps = (2.5e10 / (2.0 * (m * k * n) as f64)).clamp(3.0, 2000.0) as usize;
        let time = |f: &dyn Fn() -> Result<(), low_level::Error>| {
            for _ in 0..reps.div_ceil(10) {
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
        let cell = |dt: f64| format!("{:.1} ({:.0})", dt * 1e6, gf(dt));
        // An AMX column: the time of `f`, or a note where the CPU has no AMX.
        let amx_cell = |f: &dyn Fn() -> Result<(), low_level::Error>| {
            Ok::<String, low_level::Error>(match amx {
                true => cell(time(f)?),
                false => "no AMX here".to_string(),
            })
        };
        let tiles = amx_cell(&|| {
            low_level::cpu::amx::linear(&x, &wb, None)?;
            Ok(())
        })?;
        // The training product (`amx_train`, f32 weight rounded per call), forward only.
        let train_fwd = amx_cell(&|| {
            low_level::cpu::amx_train::linear(&x, &w)?;
            Ok(())
        })?;
        println!(
            "{m} x {k} x {n}: {} | {} | {tiles} | {train_fwd}",
            cell(candle),
            cell(ours)
        );
    }
    Ok(())
}

/// `-- product M K N`: `x[M, K] wᵀ` for a bf16 `[N, K]` weight on the tile kernel, 50 times
/// over the same weight (cached where it fits), the time and FLOP rate of one.
fn product(dev: &Device) -> Result<(), low_level::Error> {
    if !low_level::cpu::amx::available() {
        println!("no AMX here");
        return Ok(());
    }
    let dim = |i: usize| -> Result<usize, low_level::Error> {
        std::env::args()
            .nth(i)
            .and_then(|a| a.parse().ok())
            .ok_or_else(|| low_level::Error::Input("usage: -- product M K N".into()))
    };
    let (m, k, n) = (dim(2)?, dim(3)?, dim(4)?);
    let w = Tensor::randn(0f32, 1., (n, k), dev)?.to_dtype(DType::BF16)?;
    let x = Tensor::randn(0f32, 1., (m, k), dev)?;
    let tiled = low_level::cpu::amx::TiledWeight::new(&w)?
        .ok_or_else(|| low_level::Error::Input("the tile kernel does not run here".into()))?;
    // The weight as rows (laid out as B tiles per pass past four input blocks) and laid out as
    // tiles once, as `exec::InferencePlan` does for the backbone.
    let weights: [(&str, low_level::cpu::amx::Weight); 2] =
        [("rows", (&w).into()), ("tiled at load", (&tiled).into())];
    for (name, weight) in weights {
        low_level::cpu::amx::linear(&x, weight, None)?;
        let reps = 50;
        let t = std::time::Instant::now();
        for _ in 0..reps {
            low_level::cpu::amx::linear(&x, weight, None)?;
        }
        let s = t.elapsed().as_secs_f64() / reps as f64;
        println!(
            "{m} x {k} x {n}, weight {name}: {:.2} ms ({:.0} GFLOP/s)",
            s * 1e3,
            2.0 * (m * n * k) as f64 / s / 1e9
        );
    }
    Ok(())
}

/// `-- stream`: the 3.3B expert's suffix shapes (51 rows) over 18 layers' worth of distinct
/// bf16 weights (~600 MB, more than the caches hold), as a denoising step streams them, against
/// the same products on one weight per shape that stays cached.
fn stream(dev: &Device) -> Result<(), low_level::Error> {
    if !low_level::cpu::amx::available() {
        println!("no AMX here");
        return Ok(());
    }
    let m = 51;
    let layer = [
        (1024, 2048),
        (1024, 256),
        (1024, 256),
        (2048, 1024),
        (1024, 4096),
        (1024, 4096),
        (4096, 1024),
    ];
    let products = DistinctLayers::new(dev, m, &layer, 18)?;
    let weights = &products.weights;
    let (bytes, flops): (usize, usize) = weights
        .iter()
        .map(|w| (w.elem_count() * 2, 2 * m * w.elem_count()))
        .fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    let run = |ws: &[Tensor], reps: usize| -> Result<f64, low_level::Error> {
        let mut t = 0.0;
        for _ in 0..reps {
            t += products.run(ws)?;
        }
        Ok(t / reps as f64)
    };
    run(weights, 1)?;
    let streamed = run(weights, 5)?;
    let cached = run(&weights[..7], 18 * 5)? * 18.0;
    println!(
        "one step's expert products, {m} rows, {:.0} MB of bf16 weights: streamed {:.1} ms ({:.0} GFLOP/s, {:.1} GB/s), one layer's weights cached {:.1} ms ({:.0} GFLOP/s)",
        bytes as f64 / 1e6,
        streamed * 1e3,
        flops as f64 / streamed / 1e9,
        bytes as f64 / streamed / 1e9,
        cached * 1e3,
        flops as f64 / cached / 1e9
    );
    Ok(())
}

/// `-- attention`: the 3.3B preset's attention products (8 query heads on one K/V head of 256),
/// candle's f32 matmul against the bf16 tile product of both operands (`amx_train::matmul_nt`).
fn attention(dev: &Device) -> Result<(), low_level::Error> {
    if !low_level::cpu::amx::available() {
        println!("no AMX here");
        return Ok(());
    }
    // (queries, keys): the suffix's 51 against 816 + 51 keys, the prefix's 816 against 816.
    for (lq, lk) in [(51, 867), (816, 816)] {
        let (rows, hd) = (8 * lq, 256);
        let q = Tensor::randn(0f32, 1., (1, rows, hd), dev)?;
        let k = Tensor::randn(0f32, 1., (1, lk, hd), dev)?;
        let p = Tensor::randn(0f32, 1., (1, rows, lk), dev)?;
        let v = Tensor::randn(0f32, 1., (1, lk, hd), dev)?;
        let reps = if lq < 100 { 200 } else { 10 };
        let time = |f: &dyn Fn() -> Result<(), low_level::Error>| {
            f()?;
            let t = std::time::Instant::now();
            for _ in 0..reps {
                f()?;
            }
            Ok::<f64, low_level::Error>(t.elapsed().as_secs_f64() / reps as f64 * 1e6)
        };
        let qk_f32 = time(&|| {
            q.matmul(&k.t()?)?;
            Ok(())
        })?;
        let pv_f32 = time(&|| {
            p.matmul(&v)?;
            Ok(())
        })?;
        let qk_amx = time(&|| {
            low_level::cpu::amx_train::matmul_nt(&q, &k)?;
            Ok(())
        })?;
        let pv_amx = time(&|| {
            let vt = v.transpose(1, 2)?.contiguous()?;
            low_level::cpu::amx_train::matmul_nt(&p, &vt)?;
            Ok(())
        })?;
        let pv_nn = time(&|| {
            low_level::cpu::amx_train::matmul_nn(&p, &v)?;
            Ok(())
        })?;
        let gf = |us: f64, n: usize| 2.0 * (rows * lk * hd) as f64 / us / 1e3 / n as f64;
        println!(
            "{rows} x {lk} keys x {hd}: q kᵀ f32 {qk_f32:.0} us ({:.0} GFLOP/s), tiles {qk_amx:.0} us ({:.0}); p v f32 {pv_f32:.0} us ({:.0}), tiles with vᵀ {pv_amx:.0} us ({:.0}), tiles reading v as it lies {pv_nn:.0} us ({:.0})",
            gf(qk_f32, 1), gf(qk_amx, 1), gf(pv_f32, 1), gf(pv_amx, 1), gf(pv_nn, 1)
        );
    }
    Ok(())
}

/// `-- stream prefix`: the backbone's products over the 3-camera prefix (816 rows), four layers
/// of distinct weights (840 MB), best of three.
fn stream_prefix(dev: &Device) -> Result<(), low_level::Error> {
    if !low_level::cpu::amx::available() {
        println!("no AMX here");
        return Ok(());
    }
    // The backbone's products over the 816-token prefix, four layers of distinct weights.
    let m = 816;
    let layer = [
        (2048, 2048),
        (2048, 256),
        (2048, 256),
        (2048, 2048),
        (2048, 16384),
        (2048, 16384),
        (16384, 2048),
    ];
    let products = DistinctLayers::new(dev, m, &layer, 4)?;
    let flops: usize = products
        .weights
        .iter()
        .map(|w| 2 * m * w.elem_count())
        .sum();
    // The same weights laid out as tiles once (`amx::TiledWeight`, as `Pi0Model` does at load),
    // timed alternately with the rows.
    let tiled = products
        .weights
        .iter()
        .map(|w| Ok(low_level::cpu::amx::TiledWeight::new(w)?.expect("AMX is here")))
        .collect::<Result<Vec<_>, low_level::Error>>()?;
    let run_tiled = || -> Result<f64, low_level::Error> {
        let t = std::time::Instant::now();
        for w in &tiled {
            let x = &products.inputs[&w.dims().1];
            low_level::cpu::amx::linear(x, w, None)?;
        }
        Ok(t.elapsed().as_secs_f64())
    };
    products.run(&products.weights)?;
    run_tiled()?;
    let (mut rows, mut tiles) = (Vec::new(), Vec::new());
    for _ in 0..3 {
        rows.push(products.run(&products.weights)?);
        tiles.push(run_tiled()?);
    }
    for (name, runs) in [("rows laid out per pass", &rows), ("tiled at load", &tiles)] {
        let t = runs.iter().cloned().fold(f64::MAX, f64::min);
        println!(
            "four backbone layers' products over {m} rows, weights {name}: {:.0} ms ({:.0} GFLOP/s), runs {:?}",
            t * 1e3,
            flops as f64 / t / 1e9,
            runs.iter().map(|x| (x * 1e3).round()).collect::<Vec<_>>()
        );
    }
    Ok(())
}

/// `count` layers of distinct bf16 weights of the given `(k, n)` shapes, and an f32 input of `m`
/// rows for each k.
struct DistinctLayers {
    weights: Vec<Tensor>,
    inputs: std::collections::BTreeMap<usize, Tensor>,
}

impl DistinctLayers {
    fn new(
        dev: &Device,
        m: usize,
        layer: &[(usize, usize)],
        count: usize,
    ) -> Result<Self, low_level::Error> {
        let mut weights = Vec::new();
        let mut inputs = std::collections::BTreeMap::new();
        for _ in 0..count {
            for &(k, n) in layer {
                weights.push(Tensor::randn(0f32, 1., (n, k), dev)?.to_dtype(DType::BF16)?);
                if let std::collections::btree_map::Entry::Vacant(e) = inputs.entry(k) {
                    e.insert(Tensor::randn(0f32, 1., (m, k), dev)?);
                }
            }
        }
        Ok(DistinctLayers { weights, inputs })
    }

    /// Seconds for one product with each of `ws` (some of `self.weights`), in order.
    fn run(&self, ws: &[Tensor]) -> Result<f64, low_level::Error> {
        let t = std::time::Instant::now();
        for w in ws {
            let x = &self.inputs[&w.dims2()?.1];
            low_level::cpu::amx::linear(x, w, None)?;
        }
        Ok(t.elapsed().as_secs_f64())
    }
}
