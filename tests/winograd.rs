//! The Winograd path of the stride-1 convolutions gives the im2col path's outputs and
//! gradients (input, weight, bias, and through a ConvLSTM's state) within 1e-4 relative
//! (max-norm) on every layer shape of the study's image models, and on edge tiles. One test
//! function: the path is a process-wide switch.

#[path = "../benchmarks/layer_shapes.rs"]
#[allow(dead_code)]
mod layer_shapes;

use layer_shapes::{forward_backward as run, relative, LayerShape, LAYERS};
use tactile_bench::ops::conv::winograd::{self, Choice};

#[test]
fn winograd_gives_im2col_results_on_every_layer_of_the_image_models() {
    let edges = [
        LayerShape {
            name: "3×3 on 7×5 (edge tiles)",
            k: 3,
            constants: 2,
            planes: 5,
            cout: 6,
            size: 7,
            hidden: 0,
            batch: 3,
        },
        LayerShape {
            name: "5×5 ConvLSTM on 5×5 (edge tiles)",
            k: 5,
            constants: 0,
            planes: 6,
            cout: 12,
            size: 5,
            hidden: 3,
            batch: 2,
        },
    ];
    for s in LAYERS.iter().chain(&edges) {
        let batch = s.batch.min(8);
        winograd::set_choice(Choice::Off);
        let im2col = run(s, batch, 2);
        winograd::set_choice(Choice::Always);
        let tiled = run(s, batch, 2);
        for ((what, a), (_, b)) in tiled.iter().zip(&im2col) {
            let err = relative(a, b);
            assert!(err <= 1e-4, "{}: {what} differs by {err:e} (relative, max-norm)", s.name);
        }
        // Rounding differs between the paths: equal outputs would mean one path ran twice.
        assert!(relative(&tiled[0].1, &im2col[0].1) > 0.0, "{}: the paths gave the same bits", s.name);
    }
}

/// The measured choice (`results/winograd.md`): im2col for the layers where Winograd measured
/// slower, Winograd for the others.
#[test]
fn the_measured_choice_takes_winograd_where_it_measured_faster() {
    let slower = ["actvp conv2", "pmn conv1", "pmn outconv"];
    for s in &LAYERS {
        // A ConvLSTM past its first step reads its input and its hidden planes.
        let planes = s.planes + s.hidden;
        let chosen = winograd::measured_faster(s.k, (s.size, s.size), planes, s.cout);
        assert_eq!(chosen, !slower.contains(&s.name), "{}", s.name);
    }
}
