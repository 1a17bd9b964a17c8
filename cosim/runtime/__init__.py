"""Running an episode: the static world (`world`), the user's specs parsed once (`specs`), the
controllers they name (`controller_factory`), the loop (`episode`, `step`), its judge (`judge`,
`collision`, `protocols`), the record it yields (`results`, `keys`) and the gymnasium face of one
episode (`env`; its configuration `env_config`, observations `env_observations` and top-down view
`env_topdown`)."""
