use handmodel::kinematics::grid::{PAPER_GRID_LEN, paper_grid_q};
use handmodel::kinematics::*;
use std::time::Instant;
fn main() {
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    let opts = IkOptions { position_tolerance: 1e-11, ..Default::default() };
    let (mut ok, mut rec, mut exact_miss, mut other) = (0, 0, 0, 0);
    let mut times = Vec::new();
    let mut iters = Vec::new();
    for i in 0..PAPER_GRID_LEN {
        let q = paper_grid_q(&model, i);
        let theta = m.joint_angles(&q).unwrap();
        let target = model.tip_position(Finger::Index, &theta);
        let t0 = Instant::now();
        let s = model.inverse(Modality::Circular, &[IkTarget::position(Finger::Index, target)], None, &opts).unwrap();
        times.push(t0.elapsed().as_nanos() as f64);
        iters.push(s.iterations);
        if s.position_residual < 1e-6 { ok += 1; }
        let err = Finger::Index.joints().iter().map(|j| (s.theta.get(*j) - theta.get(*j)).abs()).fold(0.0, f64::max);
        if err < 0.01f64.to_radians() { rec += 1 } else if s.position_residual < 1e-10 { exact_miss += 1 } else { other += 1; if other < 5 { println!("miss {i} res {} err {} it {} starts {}", s.position_residual, err.to_degrees(), s.iterations, s.starts); } }
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    iters.sort();
    println!("ok {ok} rec {rec} exact_miss {exact_miss} other {other} median {} ns p99 {} ns max {} iters med {} p99 {}", times[32000], times[63360], times[63999], iters[32000], iters[63360]);
}
