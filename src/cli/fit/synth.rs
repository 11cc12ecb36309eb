//! `synth`: a synthetic sweep made with the discrete model, and the `--params` syntax
//! both commands read.

use super::*;

/// Parses `k=..,alpha=..,beta=..,gamma=..[,n=..][,x0=..]`.
pub fn parse_params(spec: &str) -> Result<BoucWenParams> {
    let mut p = BoucWenParams {
        n: 1.0,
        x0_um: 0.0,
        ..BoucWenParams::REFERENCE
    };
    let mut seen = Vec::new();
    for part in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let (name, value) = part
            .split_once('=')
            .ok_or_else(|| anyhow!("--params `{part}`: expected NAME=VALUE"))?;
        let v: f64 = value
            .trim()
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite())
            .ok_or_else(|| anyhow!("--params `{part}`: `{value}` is not a finite number"))?;
        let slot = match name.trim() {
            "k" => &mut p.k_um_per_v,
            "alpha" => &mut p.alpha_um_per_v,
            "beta" => &mut p.beta_per_v,
            "gamma" => &mut p.gamma_per_v,
            "n" => &mut p.n,
            "x0" => &mut p.x0_um,
            other => bail!(
                "--params: unknown parameter `{other}`; expected k, alpha, beta, gamma, n, x0"
            ),
        };
        *slot = v;
        seen.push(name.trim().to_owned());
    }
    for required in ["k", "alpha", "beta", "gamma"] {
        if !seen.iter().any(|s| s == required) {
            bail!("--params: `{required}` is missing; give k, alpha, beta and gamma");
        }
    }
    if !p.is_valid() {
        bail!("--params: {p:?} is not a valid model (k must be > 0 and n ≥ 1)");
    }
    Ok(p)
}

/// Makes a synthetic sweep with the discrete model.
pub fn synth(
    params: &str,
    input: &Path,
    noise_um: f64,
    seed: u64,
    form: piezo_workbench::hysteresis::Discretisation,
    out: &Path,
) -> Result<()> {
    let p = parse_params(params)?;
    if !(noise_um.is_finite() && noise_um >= 0.0) {
        bail!("--noise-um must be a non-negative number, got {noise_um}");
    }
    let drive = Drive::read(input)?;
    let x = synthetic_displacement_in(form, &p, &drive.x_v, noise_um, seed);
    let sweep = Sweep {
        t_s: drive.t_s.clone(),
        x: Some(AxisRecord {
            voltage_v: drive.x_v.clone(),
            displacement_um: x,
        }),
        y: None,
    };
    piezo_workbench::sweep::write(out, &sweep)?;
    eprintln!("wrote {} rows to {}", sweep.len(), out.display());
    Ok(())
}
