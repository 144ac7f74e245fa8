# CARX-EFE (the paper's coupled agents): each agent's regressor also holds the other
# agents' past outputs. The run's `agent` section gives every other setting.
controller: arx_efe
settings:
  coupled: true
