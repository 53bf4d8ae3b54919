//! Measures training cost per component (forward + backward + Adam) at a resolution:
//! `cargo run --example speed -p mvsa-trainer -- [height width]`.

use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Distribution, Tensor};
use mvsa_domain::DomainSpec;
use mvsa_model::manifest::Variant;
use mvsa_trainer::nets::MvsaNet;
use mvsa_trainer::variants::setup;

fn main() -> anyhow::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let mut spec = DomainSpec::builtin("onion_sorting")?;
    if let [h, w] = args[..] {
        spec.input.height = h as u32;
        spec.input.width = w as u32;
    }
    let s = setup(&spec, &Variant::Mvsa, 4.0)?;
    let device = Device::default().autodiff();
    let mut net = MvsaNet::new(&s.net, &device);
    let mut optim = AdamConfig::new().init();
    let [h, w] = s.net.arch.input;
    let batch = 16;
    let window = s.net.arch.window;
    let frames = || Tensor::<4>::random([batch, 4, h, w], Distribution::Default, &device);
    let mask = Tensor::<2>::ones([batch, s.net.views], &device);
    let reps = 3;
    let mut time = |name: &str, per: usize, f: &mut dyn FnMut(&MvsaNet) -> Tensor<1>| {
        let t0 = Instant::now();
        for _ in 0..reps {
            let loss = f(&net);
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(3e-4, net.clone(), grads);
        }
        let ms = t0.elapsed().as_secs_f64() * 1e3 / (reps * per) as f64;
        println!(
            "{name:<40} {ms:7.2} ms per {}",
            if per == batch { "sample" } else { "unit" }
        );
    };
    time("state branches + heads, 3 views", batch, &mut |n| {
        n.state
            .forward(vec![frames(), frames(), frames()], mask.clone())
            .logits[0]
            .clone()
            .sum()
            .div_scalar(3.0)
    });
    time("frame encoder, 1 view (per frame)", batch, &mut |n| {
        n.action.encode(vec![frames()])[0].clone().sum()
    });
    let enc = s.net.arch.shapes()?.encoding;
    time("ConvGRU head + classifier, 3 views", batch, &mut |n| {
        let windows = (0..s.net.views)
            .map(|_| {
                (0..window)
                    .map(|_| {
                        Tensor::<4>::random(
                            [batch, enc[0], enc[1], enc[2]],
                            Distribution::Default,
                            &device,
                        )
                    })
                    .collect()
            })
            .collect();
        let f = s.net.arch.shapes().map(|x| x.state_features).unwrap_or(0);
        let feats = (0..s.net.views)
            .map(|_| Tensor::<2>::zeros([batch, f], &device))
            .collect();
        n.action.head(windows, feats, mask.clone()).logits.sum()
    });
    Ok(())
}
