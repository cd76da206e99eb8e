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
