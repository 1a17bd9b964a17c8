"""Controllers (DESIGN.md §5): the interface and options engine (`base`), the baselines, the learned
policies (`policy`), DFM-KM MPC (`dfm_km_mpc`), CFM-KM MPC (`cfm_km_mpc`), the planners' environment
predictors (`predictors`) and the one catalog of them by name (`catalog`, imported by none of them)."""
