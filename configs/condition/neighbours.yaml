# CARX-EFE with only the adjacent agents coupled: agent i keeps the past outputs of agents i - 1 and i + 1
# (on a chain of masses, the masses its springs touch). The run's `agent` section gives every other setting.
controller: arx_efe
settings:
  coupled: true
  coupling: neighbours
