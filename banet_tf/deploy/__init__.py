"""From a trained Keras model to the files a device runs, by stage (`export_run` runs them in this order).

| stage | module |
|---|---|
| the command line | `export_cli` (`banet-export`, `deploy/export_tflite.py`); `pipeline` (train, export, infer) |
| the export, step by step | `export_run` (`ExportOptions` in, `ExportResult` out) |
| the output BNs folded into the layers around them | `fold` |
| the head's forms, timed on this CPU | `forms` (and `placement`: where a GPU runtime puts each file's ops) |
| the SavedModel and the files' checks | `export` |
| conversion, one converter for every format | `conversion` |
| post-training int8 | `int8` (the float-layer selection); its passes over the file's bytes: `input_grid`, |
| | `output_ranges`, `depth_scale` |
| the integer-only file | `integer` (ai-edge-quantizer) |
| quantization-aware training, in its own process | `qat/` (`rewrite`: the tf_keras rebuild with `legacy`'s twins) |
| the parity report and its gate | `parity` |

Shared by the stages: `flatbuffer` (reading and editing a `.tflite`), `scoring` (a file's depth and its
distance from a reference), `qat_options` (the fine-tune's flags); the layer names they find layers by are
`banet_tf.models.names`.
"""
