defaults: [ideal_schema, _self_]
