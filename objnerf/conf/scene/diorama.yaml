defaults: [diorama_schema, _self_]
objects: [laptop, book, cup, bluebell]
