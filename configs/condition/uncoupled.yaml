# ARX-EFE without coupling: each agent sees only its own outputs and controls.
controller: arx_efe
settings:
  coupled: false
