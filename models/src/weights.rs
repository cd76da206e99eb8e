//! Burn modules to and from the tensor layout of [`hint_format::weights`] (PyTorch's layouts,
//! the table there): [`perception_tensors`] / [`dynamics_tensors`] export a trained module,
//! [`perception_from`] / [`dynamics_from`] build one from a checked tensor map.

use burn::module::Param;
use burn::nn::Linear;
use burn::nn::conv::Conv2d;
use burn::prelude::*;
pub use hint_format::weights::{NamedTensor, TensorMap, decode, encode};

use crate::dynamics::{DynamicsArch, DynamicsConfig, DynamicsModel};
use crate::lstm::LstmCell;
use crate::perception::{PerceptionConfig, PerceptionModel};

/// A float tensor's values, row-major.
pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("converted to f32")
}

fn transpose(data: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0.0; data.len()];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = data[r * cols + c];
        }
    }
    out
}

/// Collects tensors in the documented layout.
struct Exporter(Vec<NamedTensor>);

impl Exporter {
    fn push(&mut self, name: String, shape: Vec<usize>, data: Vec<f32>) {
        self.0.push(NamedTensor { name, shape, data });
    }

    fn linear(&mut self, prefix: &str, l: &Linear) {
        let [d_in, d_out] = l.weight.dims();
        self.push(
            format!("{prefix}.weight"),
            vec![d_out, d_in],
            transpose(&values(l.weight.val()), d_in, d_out),
        );
        if let Some(b) = &l.bias {
            self.push(format!("{prefix}.bias"), vec![d_out], values(b.val()));
        }
    }

    fn conv(&mut self, prefix: &str, c: &Conv2d) {
        let dims = c.weight.dims();
        self.push(format!("{prefix}.weight"), dims.to_vec(), values(c.weight.val()));
        if let Some(b) = &c.bias {
            self.push(format!("{prefix}.bias"), vec![dims[0]], values(b.val()));
        }
    }

    fn lstm(&mut self, prefix: &str, l: &LstmCell) {
        let [d_in, four_h] = l.input.weight.dims();
        let h = four_h / 4;
        self.push(
            format!("{prefix}.weight_ih"),
            vec![four_h, d_in],
            transpose(&values(l.input.weight.val()), d_in, four_h),
        );
        self.push(
            format!("{prefix}.weight_hh"),
            vec![four_h, h],
            transpose(&values(l.hidden.weight.val()), h, four_h),
        );
        let bias =
            l.input.bias.as_ref().map(|b| values(b.val())).unwrap_or_else(|| vec![0.0; four_h]);
        self.push(format!("{prefix}.bias"), vec![four_h], bias);
    }
}

/// The perception model's tensors.
pub fn perception_tensors(m: &PerceptionModel) -> Vec<NamedTensor> {
    let mut e = Exporter(Vec::new());
    e.conv("encoder.conv1", &m.encoder.conv1);
    e.conv("encoder.conv2", &m.encoder.conv2);
    e.conv("encoder.conv3", &m.encoder.conv3);
    for (i, l) in m.encoder.dense.iter().enumerate() {
        e.linear(&format!("encoder.dense.{i}"), l);
    }
    for (i, l) in m.head.pose.iter().enumerate() {
        e.linear(&format!("head.pose.{i}"), l);
    }
    if let Some(l) = &m.head.attend {
        e.linear("head.attend", l);
    }
    e.lstm("head.lstm", &m.head.lstm);
    e.linear("head.out1", &m.head.out1);
    e.linear("head.out2", &m.head.out2);
    e.0
}

/// The dynamics model's tensors.
pub fn dynamics_tensors(m: &DynamicsModel) -> Vec<NamedTensor> {
    let mut e = Exporter(Vec::new());
    for (i, l) in m.layers.iter().enumerate() {
        e.linear(&format!("dynamics.layers.{i}"), l);
    }
    if let Some(l) = &m.lstm {
        e.lstm("dynamics.lstm", l);
    }
    if let Some(l) = &m.init {
        e.linear("dynamics.init", l);
    }
    e.0
}

/// Takes tensors out of a map, checking names and shapes.
struct Importer<'a> {
    map: &'a TensorMap,
    used: std::collections::BTreeSet<String>,
    device: &'a Device,
}

impl Importer<'_> {
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<&NamedTensor, String> {
        let t = self.map.get(name).ok_or_else(|| format!("tensor '{name}' is missing"))?;
        if t.shape != shape {
            return Err(format!("tensor '{name}' has shape {:?}, expected {shape:?}", t.shape));
        }
        self.used.insert(name.to_string());
        Ok(t)
    }

    fn tensor<const D: usize>(&self, data: Vec<f32>, shape: [usize; D]) -> Param<Tensor<D>> {
        Param::from_tensor(Tensor::from_data(TensorData::new(data, shape), self.device))
    }

    fn linear(&mut self, prefix: &str, mut l: Linear) -> Result<Linear, String> {
        let [d_in, d_out] = l.weight.dims();
        let w = self.take(&format!("{prefix}.weight"), &[d_out, d_in])?.data.clone();
        l.weight = self.tensor(transpose(&w, d_out, d_in), [d_in, d_out]);
        if l.bias.is_some() {
            let b = self.take(&format!("{prefix}.bias"), &[d_out])?.data.clone();
            l.bias = Some(self.tensor(b, [d_out]));
        }
        Ok(l)
    }

    fn conv(&mut self, prefix: &str, mut c: Conv2d) -> Result<Conv2d, String> {
        let dims = c.weight.dims();
        let w = self.take(&format!("{prefix}.weight"), &dims)?.data.clone();
        c.weight = self.tensor(w, dims);
        if c.bias.is_some() {
            let b = self.take(&format!("{prefix}.bias"), &[dims[0]])?.data.clone();
            c.bias = Some(self.tensor(b, [dims[0]]));
        }
        Ok(c)
    }

    fn lstm(&mut self, prefix: &str, mut l: LstmCell) -> Result<LstmCell, String> {
        let [d_in, four_h] = l.input.weight.dims();
        let h = four_h / 4;
        let ih = self.take(&format!("{prefix}.weight_ih"), &[four_h, d_in])?.data.clone();
        let hh = self.take(&format!("{prefix}.weight_hh"), &[four_h, h])?.data.clone();
        let b = self.take(&format!("{prefix}.bias"), &[four_h])?.data.clone();
        l.input.weight = self.tensor(transpose(&ih, four_h, d_in), [d_in, four_h]);
        l.input.bias = Some(self.tensor(b, [four_h]));
        l.hidden.weight = self.tensor(transpose(&hh, four_h, h), [h, four_h]);
        Ok(l)
    }

    fn finish(self) -> Result<(), String> {
        let extra: Vec<&String> = self.map.keys().filter(|k| !self.used.contains(*k)).collect();
        if !extra.is_empty() {
            return Err(format!("unexpected tensors {extra:?} (the config does not have them)"));
        }
        Ok(())
    }
}

/// Widens a single-frame perception model's tensors to two stacked frames: `encoder.conv1`'s
/// input channels go from 3 to 6, the previous frame's (channels 3-5, see
/// [`crate::perception::images_to_chw`]) at zero, so the widened model computes what the
/// original did until training teaches it to use the previous frame.
///
/// # Errors
/// When `encoder.conv1.weight` is missing or not `[out, 3, k, k]`.
pub fn widen_to_stacked(tensors: &mut TensorMap) -> anyhow::Result<()> {
    let w = tensors
        .get_mut("encoder.conv1.weight")
        .ok_or_else(|| anyhow::anyhow!("no tensor encoder.conv1.weight"))?;
    let &[out, 3, kh, kw] = w.shape.as_slice() else {
        anyhow::bail!("encoder.conv1.weight is {:?}, expected [out, 3, k, k]", w.shape);
    };
    let per_out = 3 * kh * kw;
    let mut data = Vec::with_capacity(2 * w.data.len());
    for o in 0..out {
        data.extend_from_slice(&w.data[o * per_out..(o + 1) * per_out]);
        data.extend(std::iter::repeat_n(0.0, per_out));
    }
    w.data = data;
    w.shape = vec![out, 6, kh, kw];
    Ok(())
}

/// Widens a perception model without attention to `config`, which has it: the LSTM's input
/// weights get `config.attention_features()` zero columns after the pose embedding's, so the
/// widened model computes what the original did until training teaches it to use the attended
/// features, and `head.attend` takes `fresh`'s (a newly initialised model's) values, so that
/// from the first step each pose attends to cells of its own (at zero every pose would read the
/// same mean of the map, and training barely moved it: docs/RESULTS.md).
///
/// # Errors
/// When `head.lstm.weight_ih` is missing or not as wide as the pose embedding, or the model
/// already has `head.attend`.
pub fn widen_to_attention(
    tensors: &mut TensorMap,
    config: &PerceptionConfig,
    fresh: &TensorMap,
) -> anyhow::Result<()> {
    if tensors.contains_key("head.attend.weight") {
        anyhow::bail!("the model already has head.attend");
    }
    let embed = *config.pose_embed.last().ok_or_else(|| anyhow::anyhow!("no pose branch"))?;
    let extra = config.attention_features();
    let w = tensors
        .get_mut("head.lstm.weight_ih")
        .ok_or_else(|| anyhow::anyhow!("no tensor head.lstm.weight_ih"))?;
    let &[rows, cols] = w.shape.as_slice() else {
        anyhow::bail!("head.lstm.weight_ih is {:?}, expected 2-D", w.shape);
    };
    if cols != embed {
        anyhow::bail!("head.lstm.weight_ih takes {cols} inputs, the pose embedding is {embed}");
    }
    let mut data = Vec::with_capacity(rows * (cols + extra));
    for r in 0..rows {
        data.extend_from_slice(&w.data[r * cols..(r + 1) * cols]);
        data.extend(std::iter::repeat_n(0.0, extra));
    }
    w.data = data;
    w.shape = vec![rows, cols + extra];
    let shapes = config.tensor_shapes();
    for name in ["head.attend.weight", "head.attend.bias"] {
        let t = fresh.get(name).ok_or_else(|| anyhow::anyhow!("the fresh model has no {name}"))?;
        if t.shape != shapes[name] {
            anyhow::bail!("the fresh {name} is {:?}, expected {:?}", t.shape, shapes[name]);
        }
        tensors.insert(name.to_string(), t.clone());
    }
    Ok(())
}

/// Builds a perception model of `config` from `tensors`.
///
/// # Errors
/// A message naming the missing, extra or misshapen tensor.
pub fn perception_from(
    config: &PerceptionConfig,
    tensors: &TensorMap,
    device: &Device,
) -> Result<PerceptionModel, String> {
    let mut m = PerceptionModel::init(config, device);
    let mut im = Importer { map: tensors, used: Default::default(), device };
    m.encoder.conv1 = im.conv("encoder.conv1", m.encoder.conv1)?;
    m.encoder.conv2 = im.conv("encoder.conv2", m.encoder.conv2)?;
    m.encoder.conv3 = im.conv("encoder.conv3", m.encoder.conv3)?;
    m.encoder.dense = std::mem::take(&mut m.encoder.dense)
        .into_iter()
        .enumerate()
        .map(|(i, l)| im.linear(&format!("encoder.dense.{i}"), l))
        .collect::<Result<_, _>>()?;
    m.head.pose = std::mem::take(&mut m.head.pose)
        .into_iter()
        .enumerate()
        .map(|(i, l)| im.linear(&format!("head.pose.{i}"), l))
        .collect::<Result<_, _>>()?;
    if let Some(l) = m.head.attend.take() {
        m.head.attend = Some(im.linear("head.attend", l)?);
    }
    m.head.lstm = im.lstm("head.lstm", m.head.lstm)?;
    m.head.out1 = im.linear("head.out1", m.head.out1)?;
    m.head.out2 = im.linear("head.out2", m.head.out2)?;
    im.finish()?;
    Ok(m)
}

/// Builds a dynamics model of `config` from `tensors`.
///
/// # Errors
/// A message naming the missing, extra or misshapen tensor.
pub fn dynamics_from(
    config: &DynamicsConfig,
    tensors: &TensorMap,
    device: &Device,
) -> Result<DynamicsModel, String> {
    let mut m = DynamicsModel::init(config, device);
    let mut im = Importer { map: tensors, used: Default::default(), device };
    m.layers = std::mem::take(&mut m.layers)
        .into_iter()
        .enumerate()
        .map(|(i, l)| im.linear(&format!("dynamics.layers.{i}"), l))
        .collect::<Result<_, _>>()?;
    if config.arch == DynamicsArch::Lstm {
        m.lstm = Some(im.lstm("dynamics.lstm", m.lstm.take().expect("lstm arch has a cell"))?);
        m.init = Some(im.linear("dynamics.init", m.init.take().expect("lstm arch has init"))?);
    }
    im.finish()?;
    Ok(m)
}

/// Narrows a trained perception model's LSTM to `hidden` of its units, the student's start for
/// a smaller head (`hint-train perception --teacher DIR --lstm-hidden N --narrow`): the units
/// kept are those with the largest outgoing weights (the norm of a unit's column in
/// `head.lstm.weight_hh` and `head.out1.weight` together: how much its output moves the gates and
/// the output layer), in their order. Their rows of the four gates, their columns of the
/// recurrent and output weights, and their `h0` and `c0` rows of the encoder's last dense layer
/// are kept; the rest is dropped. A unit whose outgoing weights are all zero never changes the
/// model's output, so a model whose dropped units are such computes what it did. Returns the
/// kept units.
///
/// # Errors
/// When a tensor is missing or not of the shape `config` (the model's own) gives it, or
/// `hidden` is not between 1 and the model's units.
pub fn narrow_lstm(
    tensors: &mut TensorMap,
    config: &PerceptionConfig,
    hidden: usize,
) -> anyhow::Result<Vec<usize>> {
    let units = config.lstm_hidden;
    if hidden == 0 || hidden > units {
        anyhow::bail!("cannot narrow an LSTM of {units} units to {hidden}");
    }
    let shapes = config.tensor_shapes();
    let last = format!("encoder.dense.{}", config.dense.len().saturating_sub(1));
    let names = [
        "head.lstm.weight_ih".to_string(),
        "head.lstm.weight_hh".to_string(),
        "head.lstm.bias".to_string(),
        "head.out1.weight".to_string(),
        format!("{last}.weight"),
        format!("{last}.bias"),
    ];
    for name in &names {
        let t = tensors.get(name).ok_or_else(|| anyhow::anyhow!("no tensor {name}"))?;
        if Some(&t.shape) != shapes.get(name.as_str()) {
            anyhow::bail!("{name} is {:?}, expected {:?}", t.shape, shapes.get(name.as_str()));
        }
    }
    if shapes[&format!("{last}.bias")] != [2 * units] {
        anyhow::bail!("{last} does not give the LSTM's h0 ++ c0");
    }
    let hh = &tensors["head.lstm.weight_hh"];
    let out1 = &tensors["head.out1.weight"];
    let column_norm = |t: &NamedTensor, j: usize| -> f64 {
        t.data.iter().skip(j).step_by(units).map(|&v| f64::from(v) * f64::from(v)).sum()
    };
    let mut order: Vec<usize> = (0..units).collect();
    let score: Vec<f64> = (0..units).map(|j| column_norm(hh, j) + column_norm(out1, j)).collect();
    order.sort_by(|&a, &b| score[b].total_cmp(&score[a]).then(a.cmp(&b)));
    let mut kept = order[..hidden].to_vec();
    kept.sort_unstable();

    // Rows of the four gates (i, f, g, o, each `units` rows) and of h0 ++ c0.
    let gate_rows: Vec<usize> =
        (0..4).flat_map(|g| kept.iter().map(move |&j| g * units + j)).collect();
    let state_rows: Vec<usize> =
        (0..2).flat_map(|s| kept.iter().map(move |&j| s * units + j)).collect();
    let rows = |t: &mut NamedTensor, which: &[usize]| {
        let width = t.data.len() / t.shape[0];
        t.data = which.iter().flat_map(|&r| t.data[r * width..(r + 1) * width].to_vec()).collect();
        t.shape[0] = which.len();
    };
    let columns = |t: &mut NamedTensor| {
        let width = t.shape[1];
        t.data = t.data.chunks(width).flat_map(|row| kept.iter().map(|&j| row[j])).collect();
        t.shape[1] = kept.len();
    };
    let get = |tensors: &mut TensorMap, name: &str| -> NamedTensor {
        tensors.remove(name).expect("checked above")
    };
    let mut ih = get(tensors, &names[0]);
    rows(&mut ih, &gate_rows);
    let mut hh = get(tensors, &names[1]);
    rows(&mut hh, &gate_rows);
    columns(&mut hh);
    let mut bias = get(tensors, &names[2]);
    rows(&mut bias, &gate_rows);
    let mut out1 = get(tensors, &names[3]);
    columns(&mut out1);
    let mut dense_w = get(tensors, &names[4]);
    rows(&mut dense_w, &state_rows);
    let mut dense_b = get(tensors, &names[5]);
    rows(&mut dense_b, &state_rows);
    for t in [ih, hh, bias, out1, dense_w, dense_b] {
        tensors.insert(t.name.clone(), t);
    }
    Ok(kept)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Asserts that two single-frame models of `config`'s camera and 3-step horizon give the same
    /// logits (within 1e-5) for a generated image and path.
    fn assert_same_logits(config: &PerceptionConfig, a: &PerceptionModel, b: &PerceptionModel) {
        let device = Device::flex();
        let [h, w] = config.image_hw;
        let frame: Vec<u8> = (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut pixels = Vec::new();
        crate::perception::images_to_chw(&[&frame], config.image_hw, 3, &mut pixels);
        let dp: Vec<f32> = (0..9).map(|i| i as f32 * 0.1 - 0.3).collect();
        let run = |m: &PerceptionModel| {
            values(m.forward(
                Tensor::from_data(TensorData::new(pixels.clone(), [1, 3, h, w]), &device),
                Tensor::from_data(TensorData::new(dp.clone(), [1, 3, 3]), &device),
            ))
        };
        let (x, y) = (run(a), run(b));
        for (p, q) in x.iter().zip(&y) {
            assert!((p - q).abs() < 1e-5, "{x:?} vs {y:?}");
        }
    }

    #[test]
    fn a_model_narrowed_past_units_without_outgoing_weights_computes_what_it_did() {
        let device = Device::flex();
        let config = PerceptionConfig::new().with_horizon(3).with_attention(true);
        let model = PerceptionModel::init(&config, &device);
        let mut tensors: TensorMap =
            perception_tensors(&model).into_iter().map(|t| (t.name.clone(), t)).collect();
        // The odd units move nothing: their columns of the recurrent and output weights are 0.
        let units = config.lstm_hidden;
        for name in ["head.lstm.weight_hh", "head.out1.weight"] {
            let t = tensors.get_mut(name).unwrap();
            for (i, v) in t.data.iter_mut().enumerate() {
                if i % units % 2 == 1 {
                    *v = 0.0;
                }
            }
        }
        let teacher = perception_from(&config, &tensors, &device).unwrap();
        let kept = narrow_lstm(&mut tensors, &config, units / 2).unwrap();
        assert_eq!(kept, (0..units).step_by(2).collect::<Vec<_>>());
        let mut narrow = config.clone();
        narrow.lstm_hidden = units / 2;
        *narrow.dense.last_mut().unwrap() = units;
        let student = perception_from(&narrow, &tensors, &device).unwrap();

        assert_same_logits(&config, &teacher, &student);
        // A narrowed model's tensors no longer fit the wide config; nor does a wider request.
        let err = narrow_lstm(&mut tensors, &config, 8).unwrap_err().to_string();
        assert!(err.contains("head.lstm.weight_ih"), "{err}");
        let err = narrow_lstm(&mut tensors, &narrow, units).unwrap_err().to_string();
        assert!(err.contains("cannot narrow"), "{err}");
    }

    #[test]
    fn a_widened_model_ignores_the_previous_frame_until_trained() {
        let device = Device::flex();
        let config = PerceptionConfig::new().with_horizon(3);
        let model = PerceptionModel::init(&config, &device);
        let mut tensors: TensorMap =
            perception_tensors(&model).into_iter().map(|t| (t.name.clone(), t)).collect();
        widen_to_stacked(&mut tensors).unwrap();
        let stacked = config.clone().with_stack_previous(true);
        let wide = perception_from(&stacked, &tensors, &device).unwrap();

        let [h, w] = config.image_hw;
        let frame: Vec<u8> = (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect();
        let other: Vec<u8> = (0..h * w * 3).map(|i| (i * 13 % 241) as u8).collect();
        let (mut one, mut two) = (Vec::new(), Vec::new());
        crate::perception::images_to_chw(&[&frame], config.image_hw, 3, &mut one);
        crate::perception::images_to_chw(&[&frame, &other], config.image_hw, 6, &mut two);
        let dp: Vec<f32> = (0..9).map(|i| i as f32 * 0.1).collect();
        let run = |m: &PerceptionModel, pixels: Vec<f32>, c: usize| {
            values(m.forward(
                Tensor::from_data(TensorData::new(pixels, [1, c, h, w]), &device),
                Tensor::from_data(TensorData::new(dp.clone(), [1, 3, 3]), &device),
            ))
        };
        let (a, b) = (run(&model, one, 3), run(&wide, two, 6));
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
        }
        // Widening twice, or a tensor of another shape, is refused by name.
        assert!(widen_to_stacked(&mut tensors).unwrap_err().to_string().contains("conv1"));
    }

    #[test]
    fn a_model_widened_to_attention_computes_what_it_did_until_trained() {
        let device = Device::flex();
        let config = PerceptionConfig::new().with_horizon(3);
        let model = PerceptionModel::init(&config, &device);
        let to_map = |m: &PerceptionModel| -> TensorMap {
            perception_tensors(m).into_iter().map(|t| (t.name.clone(), t)).collect()
        };
        let mut tensors = to_map(&model);
        let attending = config.clone().with_attention(true);
        let fresh = to_map(&PerceptionModel::init(&attending, &device));
        widen_to_attention(&mut tensors, &attending, &fresh).unwrap();
        assert_eq!(tensors["head.attend.weight"], fresh["head.attend.weight"]);
        let wide = perception_from(&attending, &tensors, &device).unwrap();

        assert_same_logits(&config, &model, &wide);
        let [h, w] = config.image_hw;
        let frame: Vec<u8> = (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut pixels = Vec::new();
        crate::perception::images_to_chw(&[&frame], config.image_hw, 3, &mut pixels);
        // The embedding carries the map after h0 ++ c0: 50 cells of 64 channels.
        let image = Tensor::from_data(TensorData::new(pixels, [1, 3, h, w]), &device);
        assert_eq!(wide.encoder.forward(image).dims(), [1, 128 + 50 * 64]);
        let err = widen_to_attention(&mut tensors, &attending, &fresh).unwrap_err();
        assert!(err.to_string().contains("already"), "{err}");
    }
}
