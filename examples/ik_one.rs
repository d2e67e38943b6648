use handmodel::kinematics::grid::paper_grid_q;
use handmodel::kinematics::*;
fn main() {
    let i: usize = std::env::args().nth(1).unwrap().parse().unwrap();
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    let q = paper_grid_q(&model, i);
    let theta = m.joint_angles(&q).unwrap();
    let target = model.tip_position(Finger::Index, &theta);
    println!("true q deg {:?}", q.iter().map(|v| v.to_degrees()).collect::<Vec<_>>());
    for restarts in 0..3 {
    let opts = IkOptions { position_tolerance: 1e-11, max_restarts: restarts, ..Default::default() };
    let s = model.inverse(Modality::Circular, &[IkTarget::position(Finger::Index, target)], None, &opts).unwrap();
    println!("{restarts}: res {} it {} starts {} q {:?} lo {:b} hi {:b}", s.position_residual, s.iterations, s.starts, s.q().iter().map(|v| v.to_degrees()).collect::<Vec<_>>(), s.at_lower, s.at_upper);
    }
}
