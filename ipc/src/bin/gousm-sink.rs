//! `gousm-sink` (in progress).
fn main() -> anyhow::Result<()> {
    anyhow::bail!("gousm-sink is not implemented yet")
}
