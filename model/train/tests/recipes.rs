//! Every recipe that ships beside the weights is a valid training config: it parses (unknown
//! keys are errors), passes the config's checks and names a network that exists.

use gousm_train::TrainConfig;

#[test]
fn shipped_recipes_parse_and_validate() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if !p.to_string_lossy().ends_with(".recipe.toml") {
            continue;
        }
        let text = std::fs::read_to_string(&p).unwrap();
        let cfg: TrainConfig =
            toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        cfg.validate()
            .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        cfg.net_config()
            .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        n += 1;
    }
    assert!(n >= 3, "{n} recipes found in {}", dir.display());
    // The default recipe trains on real pairs with proxy labels.
    let text = std::fs::read_to_string(dir.join("default.recipe.toml")).unwrap();
    let cfg: TrainConfig = toml::from_str(&text).unwrap();
    assert!(cfg.data.proxy_labels && !cfg.data.extra_train.is_empty());
}

#[test]
fn the_proxy_filter_is_a_recipe_table() {
    // A partial table overrides what it names and keeps the defaults of the rest; a misspelt
    // key is an error, not a silently ignored setting.
    let cfg: TrainConfig = toml::from_str("[data.proxy_filter]\nuniqueness = 2.0\n").unwrap();
    let default = gousm_model::classical::ProxyFilter::default();
    assert_eq!(cfg.data.proxy_filter.uniqueness, 2.0);
    assert_eq!(cfg.data.proxy_filter.min_region, default.min_region);
    assert_eq!(cfg.data.proxy_filter.tolerance, default.tolerance);
    let none: TrainConfig = toml::from_str("").unwrap();
    assert_eq!(none.data.proxy_filter, default);
    assert!(toml::from_str::<TrainConfig>("[data.proxy_filter]\nuniqeness = 2.0\n").is_err());
}
