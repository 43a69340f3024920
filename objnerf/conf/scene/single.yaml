defaults: [single_schema, _self_]
object: cup  # cup | laptop | book | bluebell
