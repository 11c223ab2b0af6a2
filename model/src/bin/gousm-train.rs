//! `gousm-train`: unsupervised GOAT training (paper Alg 1). In progress.
fn main() -> anyhow::Result<()> {
    anyhow::bail!("gousm-train is not implemented yet")
}
