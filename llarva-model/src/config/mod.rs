//! The model's `config.json`, in llava-hf's layout (`text_config`, `vision_config`,
//! `image_token_index`, ...), with presets for the default tiny model and LLaVA-1.5-7B.
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use llarva_kernels::Activation;

mod limits;
pub use limits::{MAX_LAYERS, MAX_POSITIONS, MAX_VOCAB, MAX_WIDTH};

/// The Llama decoder's configuration, as Hugging Face's `LlamaConfig` names it.
///
/// Missing keys take Llama-2-7B / Vicuna-7B values, as llava-hf's `text_config` expects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TextConfig {
    /// Vocabulary size (rows of `embed_tokens`).
    pub vocab_size: usize,
    /// Model width.
    pub hidden_size: usize,
    /// Width of the SwiGLU MLP.
    pub intermediate_size: usize,
    /// Number of decoder layers.
    pub num_hidden_layers: usize,
    /// Query heads.
    pub num_attention_heads: usize,
    /// Key/value heads (grouped-query attention); the query heads when absent.
    pub num_key_value_heads: Option<usize>,
    /// RMSNorm epsilon.
    pub rms_norm_eps: f64,
    /// RoPE base, as transformers 4.x writes it; see [`TextConfig::rope_base`].
    pub rope_theta: f64,
    /// The RoPE settings as transformers 5.x writes them (`rope_theta`, `rope_type`); when
    /// given, its base is the one used.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rope_parameters: Option<RopeParameters>,
    /// transformers 4.x's RoPE scaling (`{"rope_type": "linear", "factor": 2.0}` ...). Only
    /// none or `"default"` is implemented; any other is refused, never ignored.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rope_scaling: Option<RopeParameters>,
    /// Width of one head when a config states it; it must be `hidden_size /
    /// num_attention_heads`, the only one implemented.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub head_dim: Option<usize>,
    /// The MLP's activation; only `"silu"` (Llama's) is implemented.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hidden_act: Option<String>,
    /// Biases on the attention projections; only `false` is implemented.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub attention_bias: bool,
    /// Biases on the MLP projections; only `false` is implemented.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub mlp_bias: bool,
    /// The longest sequence the RoPE table covers.
    pub max_position_embeddings: usize,
    /// Whether `lm_head` reuses `embed_tokens`.
    pub tie_word_embeddings: bool,
    /// The token prepended to every prompt, if any.
    pub bos_token_id: Option<u32>,
    /// The token that ends an answer.
    pub eos_token_id: Option<u32>,
}

impl Default for TextConfig {
    fn default() -> Self {
        TextConfig {
            vocab_size: 32064,
            hidden_size: 4096,
            intermediate_size: 11008,
            num_hidden_layers: 32,
            num_attention_heads: 32,
            num_key_value_heads: None,
            rms_norm_eps: 1e-5,
            rope_theta: 10000.0,
            rope_parameters: None,
            rope_scaling: None,
            head_dim: None,
            hidden_act: None,
            attention_bias: false,
            mlp_bias: false,
            max_position_embeddings: 4096,
            tie_word_embeddings: false,
            bos_token_id: Some(1),
            eos_token_id: Some(2),
        }
    }
}

/// RoPE settings: transformers 5.x's `rope_parameters`, or 4.x's `rope_scaling`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RopeParameters {
    /// The base (5.x's `rope_parameters.rope_theta`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_theta: Option<f64>,
    /// The kind of RoPE; `"default"` (or absent) is the only one implemented.
    #[serde(default, alias = "type", skip_serializing_if = "Option::is_none")]
    pub rope_type: Option<String>,
    /// Every other setting (scaling factors and the like), kept to name it in an error.
    #[serde(flatten)]
    pub other: serde_json::Map<String, serde_json::Value>,
}

impl RopeParameters {
    /// Whether these settings are plain RoPE (no scaling).
    fn is_default(&self) -> bool {
        self.rope_type.as_deref().is_none_or(|t| t == "default")
    }
}

impl TextConfig {
    /// Key/value heads.
    pub fn kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    /// Width of one head.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads.max(1)
    }

    /// The RoPE base used: `rope_parameters.rope_theta` when given (transformers 5.x), else
    /// `rope_theta`.
    ///
    /// ```
    /// let c: llarva_model::TextConfig =
    ///     serde_json::from_str(r#"{"rope_parameters": {"rope_theta": 500000.0, "rope_type": "default"}}"#)?;
    /// assert_eq!(c.rope_base(), 500000.0);
    /// # Ok::<(), serde_json::Error>(())
    /// ```
    pub fn rope_base(&self) -> f64 {
        self.rope_parameters
            .as_ref()
            .and_then(|r| r.rope_theta)
            .unwrap_or(self.rope_theta)
    }

    /// Checks the dimensions fit together, each within [`crate::MAX_WIDTH`] and its kin.
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the field at fault.
    pub fn validate(&self) -> Result<()> {
        limits::text_sizes(self)?;
        let heads = self.num_attention_heads;
        let fault = if heads == 0 || !self.hidden_size.is_multiple_of(heads) {
            Some(format!(
                "text_config.hidden_size {} is not a multiple of num_attention_heads {heads}",
                self.hidden_size
            ))
        } else if self.kv_heads() == 0 || !heads.is_multiple_of(self.kv_heads()) {
            Some(format!(
                "text_config.num_attention_heads {heads} is not a multiple of num_key_value_heads {}",
                self.kv_heads()
            ))
        } else if !self.head_dim().is_multiple_of(2) {
            Some(format!(
                "text_config head dimension {} is odd",
                self.head_dim()
            ))
        } else if self.vocab_size == 0 || self.num_hidden_layers == 0 {
            Some("text_config.vocab_size and num_hidden_layers must be positive".to_string())
        } else if !(self.rms_norm_eps.is_finite() && self.rms_norm_eps > 0.0) {
            let eps = self.rms_norm_eps;
            Some(format!(
                "text_config.rms_norm_eps {eps} must be a finite number above 0"
            ))
        } else if !(self.rope_base().is_finite() && self.rope_base() > 1.0) {
            Some(format!(
                "text_config's RoPE base {} must be a number above 1",
                self.rope_base()
            ))
        } else if let Some((key, r)) = [
            ("rope_parameters", &self.rope_parameters),
            ("rope_scaling", &self.rope_scaling),
        ]
        .into_iter()
        .find_map(|(k, r)| r.as_ref().filter(|r| !r.is_default()).map(|r| (k, r)))
        {
            Some(format!(
                "text_config.{key}.rope_type {:?} ({:?}) is not implemented: only plain RoPE (\"default\") is",
                r.rope_type.as_deref().unwrap_or_default(),
                r.other
            ))
        } else if self.head_dim.is_some_and(|d| d != self.head_dim()) {
            Some(format!(
                "text_config.head_dim {:?} is not hidden_size / num_attention_heads ({}), the only head width implemented",
                self.head_dim,
                self.head_dim()
            ))
        } else if self.hidden_act.as_deref().is_some_and(|a| a != "silu") {
            Some(format!(
                "text_config.hidden_act {:?} is not implemented: the Llama MLP is \"silu\"",
                self.hidden_act.as_deref().unwrap_or_default()
            ))
        } else if self.attention_bias || self.mlp_bias {
            Some(
                "text_config.attention_bias and mlp_bias must be false: the Llama layers here have no biases"
                    .to_string(),
            )
        } else {
            None
        };
        fault.map_or(Ok(()), |m| Err(ModelError::Config(m)))
    }
}

/// The vision transformer's configuration, as Hugging Face's `CLIPVisionConfig` names it.
///
/// Missing keys take CLIP ViT-L/14-336 values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VisionConfig {
    /// Model width.
    pub hidden_size: usize,
    /// MLP width.
    pub intermediate_size: usize,
    /// Number of encoder layers.
    pub num_hidden_layers: usize,
    /// Attention heads.
    pub num_attention_heads: usize,
    /// Input image side in pixels (square).
    pub image_size: usize,
    /// Patch side in pixels.
    pub patch_size: usize,
    /// MLP activation.
    pub hidden_act: Activation,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f64,
    /// Output channels of a convolutional stem before the patch embedding (a llarva-rs
    /// extension; empty, the default: CLIP's linear patch embedding). Each entry is a 3x3
    /// convolution of stride 2 followed by the MLP activation (Xiao et al., 2021, "Early
    /// convolutions help transformers see better"), so `k` entries halve the image `k` times
    /// and the patch embedding then reads `patch_size / 2^k`-pixel patches of the last
    /// entry's channels. Overlapping, nonlinear filters at full resolution see a small object
    /// and where it sits in its patch better than one linear map of the patch does.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub stem_channels: Vec<usize>,
}

impl Default for VisionConfig {
    fn default() -> Self {
        VisionConfig {
            hidden_size: 1024,
            intermediate_size: 4096,
            num_hidden_layers: 24,
            num_attention_heads: 16,
            image_size: 336,
            patch_size: 14,
            hidden_act: Activation::QuickGelu,
            layer_norm_eps: 1e-5,
            stem_channels: Vec::new(),
        }
    }
}

impl VisionConfig {
    /// Patches per side.
    pub fn patches_per_side(&self) -> usize {
        self.image_size / self.patch_size.max(1)
    }

    /// Image tokens the encoder yields (the class token dropped).
    pub fn num_patches(&self) -> usize {
        self.patches_per_side() * self.patches_per_side()
    }

    /// How many times the convolutional stem halves the image (`2^k`; 1 without a stem).
    pub fn stem_stride(&self) -> usize {
        1usize
            .checked_shl(self.stem_channels.len() as u32)
            .unwrap_or(0)
    }

    /// Checks the dimensions fit together, each within [`crate::MAX_WIDTH`] and its kin.
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the field at fault.
    pub fn validate(&self) -> Result<()> {
        limits::vision_sizes(self)?;
        let fault = if self.patch_size == 0 || !self.image_size.is_multiple_of(self.patch_size) {
            Some(format!(
                "vision_config.image_size {} is not a multiple of patch_size {}",
                self.image_size, self.patch_size
            ))
        } else if self.num_attention_heads == 0
            || !self.hidden_size.is_multiple_of(self.num_attention_heads)
        {
            Some(format!(
                "vision_config.hidden_size {} is not a multiple of num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            ))
        } else if self.num_hidden_layers == 0 {
            Some("vision_config.num_hidden_layers must be positive".to_string())
        } else if !(self.layer_norm_eps.is_finite() && self.layer_norm_eps > 0.0) {
            let eps = self.layer_norm_eps;
            Some(format!(
                "vision_config.layer_norm_eps {eps} must be a finite number above 0"
            ))
        } else if self.stem_channels.contains(&0) {
            Some("vision_config.stem_channels must all be positive".to_string())
        } else if self.stem_stride() == 0 || !self.patch_size.is_multiple_of(self.stem_stride()) {
            Some(format!(
                "vision_config.patch_size {} is not a multiple of the stem's stride 2^{} (one \
                 halving per stem_channels entry)",
                self.patch_size,
                self.stem_channels.len()
            ))
        } else {
            None
        };
        fault.map_or(Ok(()), |m| Err(ModelError::Config(m)))
    }
}

/// The text around the instruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PromptTemplate {
    /// `<image>\n{instruction}\n`, then the answer (the default model).
    #[default]
    Plain,
    /// Vicuna v1, as LLaVA-1.5 expects: `A chat between ... USER: <image>\n{instruction}
    /// ASSISTANT:`; the answer follows after a space (SentencePiece's `▁`).
    VicunaV1,
}

impl PromptTemplate {
    /// The prompt text for an instruction (with `image_token` where the image goes). The
    /// answer follows directly.
    ///
    /// ```
    /// use llarva_model::PromptTemplate;
    /// assert_eq!(PromptTemplate::Plain.prompt("<image>", "Go."), "<image>\nGo.\n");
    /// assert!(PromptTemplate::VicunaV1.prompt("<image>", "Go.").ends_with("USER: <image>\nGo. ASSISTANT:"));
    /// ```
    pub fn prompt(&self, image_token: &str, instruction: &str) -> String {
        match self {
            PromptTemplate::Plain => format!("{image_token}\n{instruction}\n"),
            PromptTemplate::VicunaV1 => format!(
                "A chat between a curious user and an artificial intelligence assistant. The \
                 assistant gives helpful, detailed, and polite answers to the user's questions. \
                 USER: {image_token}\n{instruction} ASSISTANT:"
            ),
        }
    }
}

fn default_feature_layer() -> i64 {
    -2
}
fn default_projector_act() -> Activation {
    Activation::Gelu
}
fn default_image_token() -> u32 {
    32000
}
fn default_mean() -> [f32; 3] {
    [0.481_454_66, 0.457_827_5, 0.408_210_73]
}
fn default_std() -> [f32; 3] {
    [0.268_629_54, 0.261_302_6, 0.275_777_1]
}

/// The whole model's `config.json`: llava-hf's keys plus LLARVA's prompt and preprocessing.
///
/// ```
/// use llarva_model::LlarvaConfig;
/// let tiny = LlarvaConfig::llarva_tiny(1400);
/// assert_eq!(tiny.vision_config.num_patches(), 64);
/// let json = serde_json::to_string(&tiny).unwrap();
/// assert_eq!(serde_json::from_str::<LlarvaConfig>(&json).unwrap(), tiny);
///
/// // A llava-hf config.json with most keys left to their defaults.
/// let hf: LlarvaConfig = serde_json::from_str(r#"{"model_type": "llava", "text_config": {"model_type": "llama"},
///     "vision_config": {"model_type": "clip_vision_model"}}"#).unwrap();
/// assert_eq!(hf, LlarvaConfig::llava_1_5_7b());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LlarvaConfig {
    /// The decoder.
    pub text_config: TextConfig,
    /// The vision encoder.
    pub vision_config: VisionConfig,
    /// The token id that stands for the image in a prompt.
    #[serde(default = "default_image_token")]
    pub image_token_index: u32,
    /// The projector's activation (`mlp2x_gelu`: Linear, GELU, Linear).
    #[serde(default = "default_projector_act")]
    pub projector_hidden_act: Activation,
    /// Which encoder hidden state feeds the projector: -1 the last layer, -2 the one before
    /// (LLaVA's choice), ...
    #[serde(default = "default_feature_layer")]
    pub vision_feature_layer: i64,
    /// Per-channel mean used to pad and normalise images (CLIP's by default).
    #[serde(default = "default_mean")]
    pub image_mean: [f32; 3],
    /// Per-channel standard deviation used to normalise images.
    #[serde(default = "default_std")]
    pub image_std: [f32; 3],
    /// The text around the instruction (Vicuna v1 when absent, as llava-hf checkpoints expect).
    #[serde(default = "default_template")]
    pub prompt_template: PromptTemplate,
    /// How answers are written (decimals, order of trace and actions).
    #[serde(default)]
    pub answer_format: llarva_prompt::Format,
    /// The action dimension used when the checkpoint has no normalisation statistics.
    #[serde(default = "default_action_dim")]
    pub default_action_dim: usize,
    /// Weight of the decoder's pointing loss (a llarva-rs extension; 0, the default: none).
    /// Above 0 the model has a small pointing head (`pointing_head.*`, query and key maps of
    /// the decoder's last states) and examples that say where their answer points
    /// ([`crate::TrainExample::pointing`]) add the cross-entropy of the answer state's scores
    /// over the image tokens against that patch: the direct signal that makes a model trained
    /// from scratch bind a colour word to the patches of that colour, which next-token
    /// prediction alone does not teach it (docs/training.md).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub pointing_weight: f64,
    /// Which encoder states feed the projector, as llava-hf names it: `"default"` (the patches,
    /// CLS dropped: LLaVA's `mm_vision_select_feature` "patch") is the only one implemented;
    /// `"full"` is refused, never ignored.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vision_feature_select_strategy: Option<String>,
    /// Whether the projector's linears have biases (transformers 5.x writes it); only `true`,
    /// LLaVA's, is implemented.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub multimodal_projector_bias: Option<bool>,
    /// The convolutional vision tower (a llarva-rs extension; `None`, the default: the ViT of
    /// `vision_config`). With it the image tokens are the cells of the tower's last map
    /// ([`LlarvaConfig::image_tokens_per_side`]); of `vision_config` only `image_size` counts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub conv_tower: Option<crate::ConvTowerConfig>,
    /// The pointing target's spread, in image pixels (a llarva-rs extension): above 0 the
    /// pointing loss is the cross-entropy against a Gaussian of this standard deviation at the
    /// target pixel, spread over the image tokens' centres; 0, the default, against the one
    /// token that holds the pixel.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub pointing_sigma_px: f64,
    /// Whether the pointing head writes the answer's points (a llarva-rs extension; `false`,
    /// the default: the decoder writes their digits, and pointing is a training-only loss at
    /// the trace's end). With it, at each trace point and at a grounding answer the state
    /// after the point's `[` scores the image tokens, the point is read from the scores
    /// (the peak token refined by its neighbours), its digits are written without the
    /// language-model head, and the pointed token's image embedding is added to the
    /// embedding of the point's first token, so that what follows is conditioned on where it
    /// pointed. Training points at every trace point and leaves the points' tokens out of the
    /// next-token loss.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub pointing_writes: bool,
    /// Label smoothing of the number tokens (a llarva-rs extension; 0, the default: none):
    /// the next-token target of a three-digit token (an action value's fraction) is a
    /// Gaussian of this standard deviation, in units of its last digit, over the three-digit
    /// tokens, so that a near miss costs less than a far one.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub number_smoothing: f64,
    /// How answer actions are normalised before they become text (a llarva-rs extension;
    /// [`crate::ActionScale::Standard`], the default: mean 0, standard deviation 1). With
    /// [`crate::ActionScale::UnitRange`] each value is `0.` and one three-digit token.
    #[serde(default, skip_serializing_if = "is_standard")]
    pub action_scale: crate::ActionScale,
    /// Whether each keyframe action's position lies at a trace point (a llarva-rs extension,
    /// with [`LlarvaConfig::pointing_writes`]; `false`, the default: the action's digits are
    /// all the decoder's). With it, action k of an answer sits at trace point k + 1 (point 0
    /// is where the gripper is now): the embedding of the image token pointed at there is
    /// added to every token of action k, so that the values it writes (the height above all)
    /// are conditioned on where it pointed, and the answer holds at least `steps + 1` points.
    /// A robot-side reader puts the action's x and y where the ray through that point meets
    /// the height the decoder wrote (`llarva_bridge::keyframe::answer_at_points`). Training data must
    /// have the trace's points at the keyframes (`llarva demos` writes them so in keyframe
    /// control).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub actions_at_points: bool,
    /// Ordered number rows (a llarva-rs extension; 0, the default: none). Above 0, a randomly
    /// initialised model's language-model head scores the three-digit tokens as a parabola in
    /// their value: token v's row is `A (u d0 - u² d1)` with `u = v / 1000 - 0.5`, `A` this
    /// scale and `d0`, `d1` two orthonormal directions drawn from the seed. A state with a
    /// component `c > 0` along `d1` and `2 c s` along `d0` then scores the values as a bell
    /// around `s`, so writing a value is a linear readout of the state (the rows train from
    /// there). Models loaded from files keep their rows.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ordinal_number_scale: f64,
    /// Weight of the fed-value loss (a llarva-rs extension, with
    /// [`LlarvaConfig::actions_at_points`]; 0, the default: none). Above 0 the image embedding
    /// each action is fed must say that action's values (as the answer writes them,
    /// normalised) along `default_action_dim` fixed orthonormal directions
    /// ([`crate::Llarva::fed_values_at`] reads them), and the squared error (summed over the
    /// values, averaged over the actions), times this weight, joins the loss. The image tokens
    /// then carry what the action at them must write (the target's height, say) in a form the
    /// decoder can read off the fed embedding; the decoder still writes every digit, and the
    /// directions are used in training only.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub fed_value_weight: f64,
}

fn is_standard(scale: &crate::ActionScale) -> bool {
    *scale == crate::ActionScale::Standard
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn default_template() -> PromptTemplate {
    PromptTemplate::VicunaV1
}

fn default_action_dim() -> usize {
    8
}

impl LlarvaConfig {
    /// The default model: a ViT (width 192, 4 layers, patch 16 on 128x128, 64 image tokens),
    /// and a Llama decoder of width 256, 4 layers, 8 query and 4 key/value heads, MLP 704,
    /// over a vocabulary of `vocab_size` tokens (the project's grammar tokenizer).
    pub fn llarva_tiny(vocab_size: usize) -> LlarvaConfig {
        LlarvaConfig {
            text_config: TextConfig {
                vocab_size,
                hidden_size: 256,
                intermediate_size: 704,
                num_hidden_layers: 4,
                num_attention_heads: 8,
                num_key_value_heads: Some(4),
                rms_norm_eps: 1e-5,
                rope_theta: 10000.0,
                max_position_embeddings: 1024,
                tie_word_embeddings: false,
                bos_token_id: Some(crate::tokenizer::BOS_ID),
                eos_token_id: Some(crate::tokenizer::EOS_ID),
                ..TextConfig::default()
            },
            vision_config: VisionConfig {
                hidden_size: 192,
                intermediate_size: 768,
                num_hidden_layers: 4,
                num_attention_heads: 3,
                image_size: 128,
                patch_size: 16,
                hidden_act: Activation::Gelu,
                layer_norm_eps: 1e-5,
                stem_channels: Vec::new(),
            },
            image_token_index: crate::tokenizer::IMAGE_ID,
            projector_hidden_act: Activation::Gelu,
            vision_feature_layer: -1,
            image_mean: [0.5; 3],
            image_std: [0.5; 3],
            prompt_template: PromptTemplate::Plain,
            // Normalised values need no more: two tokens per number (`-0.` `785`).
            answer_format: llarva_prompt::Format {
                decimals: 3,
                order: llarva_prompt::AnswerOrder::TraceFirst,
            },
            default_action_dim: 8,
            pointing_weight: 0.0,
            vision_feature_select_strategy: None,
            multimodal_projector_bias: None,
            conv_tower: None,
            pointing_sigma_px: 0.0,
            pointing_writes: false,
            number_smoothing: 0.0,
            action_scale: crate::ActionScale::Standard,
            actions_at_points: false,
            ordinal_number_scale: 0.0,
            fed_value_weight: 0.0,
        }
    }

    /// [`LlarvaConfig::llarva_tiny`]'s decoder reading the convolutional tower
    /// ([`crate::ConvTowerConfig::default`]: 16 x 16 image tokens of 8 x 8 pixels, 128 wide)
    /// and pointing at them: the pointing head, with weight 1 and a Gaussian target of 6 px,
    /// writes the answer's points ([`LlarvaConfig::pointing_writes`]), each keyframe action
    /// sits at a trace point ([`LlarvaConfig::actions_at_points`]), and the action values,
    /// mapped onto `[0.05, 0.95]` ([`crate::ActionScale::UnitRange`]), train with label
    /// smoothing of 30 ([`LlarvaConfig::number_smoothing`]) on ordered number rows of scale 100
    /// ([`LlarvaConfig::ordinal_number_scale`]).
    ///
    /// ```
    /// let c = llarva_model::LlarvaConfig::llarva_tiny_conv(llarva_model::grammar_vocab_size());
    /// assert_eq!((c.image_tokens(), c.vision_width()), (256, 128));
    /// c.validate()?;
    /// # Ok::<(), llarva_model::ModelError>(())
    /// ```
    pub fn llarva_tiny_conv(vocab_size: usize) -> LlarvaConfig {
        let mut c = LlarvaConfig::llarva_tiny(vocab_size);
        c.conv_tower = Some(crate::ConvTowerConfig::default());
        c.pointing_weight = 1.0;
        c.pointing_sigma_px = 6.0;
        c.pointing_writes = true;
        c.number_smoothing = 30.0;
        c.action_scale = crate::ActionScale::UnitRange;
        c.actions_at_points = true;
        c.ordinal_number_scale = 100.0;
        c
    }

    /// A very small model for tests and smoke runs, seconds to train: the decoder of
    /// [`LlarvaConfig::llarva_tiny`] at width 32 with 2 layers and 4 query / 2 key-value heads (and
    /// 2048 positions), and
    /// a 1-layer ViT of width 32 with patch 16 on 32x32 images (4 image tokens).
    ///
    /// ```
    /// let c = llarva_model::LlarvaConfig::llarva_micro(llarva_model::grammar_vocab_size());
    /// assert_eq!(c.vision_config.num_patches(), 4);
    /// c.validate()?;
    /// # Ok::<(), llarva_model::ModelError>(())
    /// ```
    pub fn llarva_micro(vocab_size: usize) -> LlarvaConfig {
        let mut c = LlarvaConfig::llarva_tiny(vocab_size);
        c.text_config.hidden_size = 32;
        c.text_config.intermediate_size = 64;
        c.text_config.num_hidden_layers = 2;
        c.text_config.num_attention_heads = 4;
        c.text_config.num_key_value_heads = Some(2);
        c.text_config.max_position_embeddings = 2048;
        c.vision_config.hidden_size = 32;
        c.vision_config.intermediate_size = 64;
        c.vision_config.num_hidden_layers = 1;
        c.vision_config.num_attention_heads = 2;
        c.vision_config.image_size = 32;
        c.vision_config.patch_size = 16;
        c
    }

    /// LLaVA-1.5-7B: CLIP ViT-L/14-336 (layer -2), `mlp2x_gelu`, Vicuna-7B, as llava-hf writes it.
    pub fn llava_1_5_7b() -> LlarvaConfig {
        LlarvaConfig {
            text_config: TextConfig::default(),
            vision_config: VisionConfig::default(),
            image_token_index: 32000,
            projector_hidden_act: Activation::Gelu,
            vision_feature_layer: -2,
            image_mean: default_mean(),
            image_std: default_std(),
            prompt_template: PromptTemplate::VicunaV1,
            answer_format: llarva_prompt::Format::default(),
            default_action_dim: 8,
            pointing_weight: 0.0,
            vision_feature_select_strategy: None,
            multimodal_projector_bias: None,
            conv_tower: None,
            pointing_sigma_px: 0.0,
            pointing_writes: false,
            number_smoothing: 0.0,
            action_scale: crate::ActionScale::Standard,
            actions_at_points: false,
            ordinal_number_scale: 0.0,
            fed_value_weight: 0.0,
        }
    }

    /// A config by preset name: `llarva-tiny` or `llarva-micro` (with the grammar tokenizer's
    /// vocabulary), or `llava-1.5-7b`.
    ///
    /// # Errors
    /// [`ModelError::Config`] for an unknown name.
    pub fn preset(name: &str) -> Result<LlarvaConfig> {
        match name {
            "llarva-tiny" => Ok(LlarvaConfig::llarva_tiny(
                crate::tokenizer::grammar_vocab_size(),
            )),
            "llarva-micro" => Ok(LlarvaConfig::llarva_micro(
                crate::tokenizer::grammar_vocab_size(),
            )),
            "llarva-tiny-conv" => Ok(LlarvaConfig::llarva_tiny_conv(
                crate::tokenizer::grammar_vocab_size(),
            )),
            "llava-1.5-7b" => Ok(LlarvaConfig::llava_1_5_7b()),
            other => Err(ModelError::Config(format!(
                "unknown preset {other:?}; known: llarva-tiny, llarva-tiny-conv, llarva-micro, \
                 llava-1.5-7b"
            ))),
        }
    }

    /// Reads `config.json`: a regular file of at most [`llarva_nn::MAX_JSON_BYTES`], checked
    /// before it is read.
    ///
    /// # Errors
    /// [`ModelError::Nn`] naming the file when it cannot be read, is not a regular file or is
    /// larger; [`ModelError::Json`], or [`ModelError::Config`] when the dimensions do not fit
    /// together.
    pub fn from_file(path: impl AsRef<Path>) -> Result<LlarvaConfig> {
        let path = path.as_ref();
        let text = llarva_nn::read_text_capped(path, llarva_nn::MAX_JSON_BYTES)?;
        LlarvaConfig::from_json(&text, path)
    }

    /// Parses and checks the text of a `config.json` that was read from `path` (which names
    /// it in errors).
    ///
    /// # Errors
    /// [`ModelError::Json`] naming `path`, or [`ModelError::Config`] when the dimensions do
    /// not fit together.
    pub fn from_json(text: &str, path: &Path) -> Result<LlarvaConfig> {
        let config: LlarvaConfig =
            serde_json::from_str(text).map_err(|source| ModelError::Json {
                path: path.to_path_buf(),
                source,
            })?;
        config.validate()?;
        Ok(config)
    }

    /// Checks every part.
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the field at fault.
    pub fn validate(&self) -> Result<()> {
        self.text_config.validate()?;
        self.vision_config.validate()?;
        if let Some(s) = self
            .vision_feature_select_strategy
            .as_deref()
            .filter(|s| *s != "default")
        {
            return Err(ModelError::Config(format!(
                "vision_feature_select_strategy {s:?} is not implemented: only \"default\" (the patch states, CLS dropped) is"
            )));
        }
        if self.multimodal_projector_bias == Some(false) {
            return Err(ModelError::Config(
                "multimodal_projector_bias false is not implemented: the projector's linears have biases".into(),
            ));
        }
        if let Some(tower) = &self.conv_tower {
            tower
                .check(self.vision_config.image_size)
                .map_err(ModelError::Config)?;
        }
        if self.pointing_writes && self.pointing_weight <= 0.0 {
            return Err(ModelError::Config(
                "pointing_writes needs the pointing head: a pointing_weight above 0".into(),
            ));
        }
        if self.actions_at_points && !self.pointing_writes {
            return Err(ModelError::Config(
                "actions_at_points needs pointing_writes: the actions sit at written points".into(),
            ));
        }
        if self.actions_at_points
            && self.answer_format.order != llarva_prompt::AnswerOrder::TraceFirst
        {
            return Err(ModelError::Config(
                "actions_at_points needs the trace first: the actions sit at its points".into(),
            ));
        }
        if self.fed_value_weight > 0.0 && !self.actions_at_points {
            return Err(ModelError::Config(
                "fed_value_weight needs actions_at_points: the values are of actions fed a \
                 pointed token"
                    .into(),
            ));
        }
        for (name, value) in [
            ("fed_value_weight", self.fed_value_weight),
            ("number_smoothing", self.number_smoothing),
            ("ordinal_number_scale", self.ordinal_number_scale),
            ("pointing_sigma_px", self.pointing_sigma_px),
            ("pointing_weight", self.pointing_weight),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ModelError::Config(format!(
                    "{name} {value} must be a number >= 0"
                )));
            }
        }
        let layers = self.vision_config.num_hidden_layers as i64;
        if self.vision_feature_layer == 0 || self.vision_feature_layer.abs() > layers {
            return Err(ModelError::Config(format!(
                "vision_feature_layer {} is outside -{layers}..=-1 and 1..={layers}",
                self.vision_feature_layer
            )));
        }
        if self.image_std.iter().any(|s| *s <= 0.0 || !s.is_finite()) {
            return Err(ModelError::Config(format!(
                "image_std {:?} must be positive",
                self.image_std
            )));
        }
        Ok(())
    }

    /// Image tokens per side: the convolutional tower's last map's
    /// ([`ConvTowerConfig::tokens_per_side`](crate::ConvTowerConfig::tokens_per_side)), or the
    /// ViT's patches per side.
    pub fn image_tokens_per_side(&self) -> usize {
        match &self.conv_tower {
            Some(t) => t.tokens_per_side(self.vision_config.image_size),
            None => self.vision_config.patches_per_side(),
        }
    }

    /// Image tokens in the decoder's sequence (the square of
    /// [`LlarvaConfig::image_tokens_per_side`]).
    pub fn image_tokens(&self) -> usize {
        self.image_tokens_per_side().pow(2)
    }

    /// The width of an image token before the projector: the convolutional tower's last
    /// channels, or the ViT's width.
    pub fn vision_width(&self) -> usize {
        match &self.conv_tower {
            Some(t) => t.width(),
            None => self.vision_config.hidden_size,
        }
    }

    /// How many encoder layers run: all of them for -1, one fewer for -2, k for k > 0.
    pub fn vision_layers_used(&self) -> usize {
        let n = self.vision_config.num_hidden_layers as i64;
        let used = if self.vision_feature_layer < 0 {
            n + 1 + self.vision_feature_layer
        } else {
            self.vision_feature_layer
        };
        used.clamp(0, n) as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn text(json: &str) -> TextConfig {
        serde_json::from_str(json).unwrap_or_else(|e| panic!("{json}: {e}"))
    }

    #[test]
    fn the_rope_base_comes_from_either_transformers_layout() {
        assert_eq!(text(r#"{"rope_theta": 20000.0}"#).rope_base(), 20000.0);
        let five = text(r#"{"rope_parameters": {"rope_theta": 500000.0, "rope_type": "default"}}"#);
        assert_eq!(five.rope_base(), 500000.0);
        five.validate().unwrap_or_else(|e| panic!("{e}"));
        // Written back, it reads the same.
        let back: TextConfig =
            serde_json::from_str(&serde_json::to_string(&five).unwrap_or_default())
                .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(back, five);
        assert_eq!(TextConfig::default().rope_base(), 10000.0);
    }

    #[test]
    fn settings_that_change_the_arithmetic_are_refused_by_name() {
        for (json, names) in [
            (
                r#"{"rope_scaling": {"rope_type": "linear", "factor": 2.0}}"#,
                "rope_scaling.rope_type \"linear\"",
            ),
            (
                r#"{"rope_scaling": {"type": "dynamic", "factor": 2.0}}"#,
                "rope_scaling.rope_type \"dynamic\"",
            ),
            (
                r#"{"rope_parameters": {"rope_theta": 500000.0, "rope_type": "llama3", "factor": 8.0}}"#,
                "rope_parameters.rope_type \"llama3\"",
            ),
            (r#"{"head_dim": 64}"#, "text_config.head_dim Some(64)"),
            (r#"{"hidden_act": "gelu"}"#, "hidden_act \"gelu\""),
            (r#"{"attention_bias": true}"#, "attention_bias"),
            (r#"{"rope_theta": 0.0}"#, "RoPE base 0"),
            (r#"{"mlp_bias": true}"#, "mlp_bias"),
        ] {
            let err = text(json).validate().expect_err(json).to_string();
            assert!(err.contains(names), "{json}: {err}");
        }
        // The whole config: the projector's input and biases.
        for (json, names) in [
            (
                r#"{"text_config": {}, "vision_config": {}, "vision_feature_select_strategy": "full"}"#,
                "vision_feature_select_strategy \"full\"",
            ),
            (
                r#"{"text_config": {}, "vision_config": {}, "multimodal_projector_bias": false}"#,
                "multimodal_projector_bias false",
            ),
        ] {
            let c: LlarvaConfig =
                serde_json::from_str(json).unwrap_or_else(|e| panic!("{json}: {e}"));
            let err = c.validate().expect_err(json).to_string();
            assert!(err.contains(names), "{json}: {err}");
        }
        let fine: LlarvaConfig = serde_json::from_str(
            r#"{"text_config": {}, "vision_config": {}, "vision_feature_select_strategy": "default", "multimodal_projector_bias": true}"#,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        fine.validate().unwrap_or_else(|e| panic!("{e}"));
        // What plain Llama configs say is accepted.
        for json in [
            r#"{"rope_scaling": null, "hidden_act": "silu", "head_dim": 128}"#,
            r#"{"rope_scaling": {"rope_type": "default"}, "attention_bias": false}"#,
        ] {
            text(json)
                .validate()
                .unwrap_or_else(|e| panic!("{json}: {e}"));
        }
    }
}
