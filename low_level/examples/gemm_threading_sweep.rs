//! `cargo run --release -p low_level --example gemm_threading_sweep -- [preset] [rounds] [iters]`:
//! the policy latency of one preset (f32) under several values of gemm's threading threshold
//! (the m·n·k below which a matmul runs on the calling thread), interleaved round by round so
//! the machine's background load hits every setting alike.

use low_level::tools::bench;
use low_level::{Pi0Config, WeightDtype};

fn main() -> Result<(), low_level::Error> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let name = args.first().map(String::as_str).unwrap_or("small");
    let rounds: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(3);
    let iters: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5);
    let cfg = Pi0Config::preset(name)?;
    let default = gemm::get_threading_threshold();
    let settings = [default, default * 4, default * 16, default * 64, usize::MAX];
    let mut totals = vec![Vec::new(); settings.len()];
    for round in 0..rounds {
        for (i, &thr) in settings.iter().enumerate() {
            gemm::set_threading_threshold(thr);
            let r = bench::policy(
                name,
                &cfg,
                WeightDtype::F32,
                iters,
                bench::Observed::full(&cfg),
            )?;
            eprintln!(
                "round {round} threshold {thr:>20}: images {:.1} prefix {:.1} suffix {:.1} total {:.1} ms",
                r.image_encoders_ms, r.prefix_ms, r.suffix_ms, r.total_ms
            );
            totals[i].push(r.total_ms);
        }
    }
    gemm::set_threading_threshold(default);
    println!("threshold (m·n·k)      median total ms   vs default");
    let med = |v: &Vec<f64>| {
        let mut v = v.clone();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let base = med(&totals[0]);
    for (thr, t) in settings.iter().zip(&totals) {
        let label = if *thr == usize::MAX {
            "never parallel".to_string()
        } else {
            thr.to_string()
        };
        println!("{label:<22} {:>15.1} {:>11.2}x", med(t), base / med(t));
    }
    Ok(())
}
