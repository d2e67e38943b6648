use handmodel::kinematics::grid::paper_grid_q;
use handmodel::kinematics::*;
use nalgebra::{Matrix3x2, Vector2};
fn main() {
    let i: usize = std::env::args().nth(1).unwrap().parse().unwrap();
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    let q = paper_grid_q(&model, i);
    let theta = m.joint_angles(&q).unwrap();
    let target = model.tip_position(Finger::Index, &theta);
    println!("true q deg FE {:.3} AA {:.3} LCMC {:.3}", q[0].to_degrees(), q[1].to_degrees(), q[4].to_degrees());
    let f = |qq: &Vec<f64>| model.tip_position(Finger::Index, &m.resolved().joint_angles(qq)) - target;
    let mut qq = q.clone();
    for c in 0..=30 {
        qq[4] = (c as f64 * 0.5).to_radians();
        for _ in 0..50 {
            let r = f(&qq);
            let h = 1e-7;
            let mut j = Matrix3x2::zeros();
            for (col, k) in [0usize, 1].iter().enumerate() { let mut a = qq.clone(); a[*k] += h; let mut b = qq.clone(); b[*k] -= h; j.set_column(col, &((f(&a) - f(&b)) / (2.0 * h))); }
            let d = (j.transpose() * j).try_inverse().unwrap() * (j.transpose() * r);
            qq[0] -= d[0]; qq[1] -= d[1];
            let _ = Vector2::<f64>::zeros();
        }
        let r = f(&qq);
        println!("LCMC {:.1}: res {:.3e} FE {:.4} AA {:.4}", c as f64 * 0.5, r.norm(), qq[0].to_degrees(), qq[1].to_degrees());
    }
}
