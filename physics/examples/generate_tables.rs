//! Write the synthetic 16d, 32d and north-linac cavity tables and print their calibration.
//!
//! `cargo run --release -p lcrl-physics --example generate_tables [-- DIR]`
//! writes `DIR/16d.csv`, `DIR/32d.csv` and `DIR/north-linac.csv` (default `physics/tables/`).
//! The generator is seeded, so this reproduces the checked-in files exactly; a test in
//! `lcrl_physics::tablegen` checks that they agree.
//!
//! `... --example generate_tables -- --search N` instead prints, per problem, the first seed
//! below N whose table meets the calibration targets: how the seeds in `TABLE_SPECS` were
//! chosen.

use std::path::PathBuf;

use lcrl_physics::tablegen::{TABLE_SPECS, find_seed, generate, table_file};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("--search") {
        let limit: u64 = match args.get(1) {
            Some(n) => n.parse()?,
            None => 10_000,
        };
        for spec in TABLE_SPECS {
            match find_seed(spec, 0..limit)? {
                Some((seed, _, c)) => println!(
                    "{}: first seed {seed} (min heat {:.2} W, trip there {:.3} /h; min trip \
                     {:.5} /h, heat there {:.2} W)",
                    spec.problem, c.min_heat, c.trip_at_min_heat, c.min_trip, c.heat_at_min_trip
                ),
                None => println!("{}: no seed below {limit} meets the targets", spec.problem),
            }
        }
        return Ok(());
    }
    let dir = args
        .first()
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tables"));
    std::fs::create_dir_all(&dir)?;

    println!(
        "| problem | seed | Q scale | trip shift d | min heat W | trip there /h | min trip /h \
         | heat there W | E MeV (min heat, min trip) | targets met |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for spec in TABLE_SPECS {
        let (linac, c) = generate(spec)?;
        let path = dir.join(format!("{}.csv", spec.problem));
        std::fs::write(&path, table_file(spec, &linac, &c))?;
        println!(
            "| {} | {} | {:.4} | {:.4} | {:.2} | {:.3} | {:.5} | {:.2} | {:.2}, {:.2} | {} |",
            spec.problem,
            spec.seed,
            c.q_scale,
            c.trip_shift,
            c.min_heat,
            c.trip_at_min_heat,
            c.min_trip,
            c.heat_at_min_trip,
            c.energy_at_min_heat,
            c.energy_at_min_trip,
            if c.meets(&spec.targets) { "yes" } else { "NO" },
        );
        eprintln!(
            "{}: uncalibrated min heat {:.3} W (trip {:.4} /h), min trip {:.6} /h (heat {:.3} W); \
             wrote {}",
            spec.problem,
            c.raw_min_heat,
            c.raw_trip_at_min_heat,
            c.raw_min_trip,
            c.raw_heat_at_min_trip,
            path.display()
        );
    }
    Ok(())
}
