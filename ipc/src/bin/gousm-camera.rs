//! `gousm-camera` (in progress).
fn main() -> anyhow::Result<()> {
    anyhow::bail!("gousm-camera is not implemented yet")
}
