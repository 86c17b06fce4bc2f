//! T5 v1.1 text encoder (transformers `T5EncoderModel`) and the T5 tokenizer.
