//! Plans and evaluations on the device: [`GpuEvaluator::run`] records a list of passes over
//! an [`Upload`]'s buffers in one submission with one readback; `plan_device` builds the passes
//! of a whole MPPI or CEM plan (sampling and update on the device, `MODE_*` of
//! `shaders/layout.wgsl`).

use super::buffers::Pool;
use super::layout::{
    MAX_ROUNDS, MODE_CEM_GAUSSIAN, MODE_CEM_UNIFORM, MODE_MPPI, MODE_PLAN_BEST, MODE_PLAN_MEAN,
    Pass, plan_result_offset,
};
use super::upload::Upload;
use super::{GpuEvaluator, SAMPLES_PER_WORKGROUP};
use crate::eval::{EvalError, EvalRequest, Evaluator, Samples, check_request};
use crate::plan::{ActionSpace, DevicePlanner, Plan, PlanRequest};
use crate::rng;

impl GpuEvaluator {
    /// Records `passes` (pipeline, pass settings, workgroups) over `job`'s buffers and reads back
    /// either the outputs or the plan slots.
    pub(super) fn run(
        &self,
        pool: &mut Pool,
        job: &Upload,
        passes: &[(&wgpu::ComputePipeline, Pass, [u32; 3])],
        read_plan: bool,
    ) -> Result<Vec<f32>, EvalError> {
        let ctx = &*self.ctx;
        ctx.check()?;
        let (dev, queue) = (&ctx.device, &ctx.queue);
        let h = self.perception.horizon;
        let align = dev.limits().min_uniform_buffer_offset_alignment.max(256) as usize;
        let mut uniforms = vec![0u8; passes.len().max(1) * align];
        for (i, (_, pass, _)) in passes.iter().enumerate() {
            uniforms[i * align..i * align + size_of::<Pass>()]
                .copy_from_slice(bytemuck::bytes_of(pass));
        }
        let out_floats = job.total * h * 5;
        let contents: [(&[u8], u64); 7] = [
            (&uniforms, uniforms.len() as u64),
            (bytemuck::cast_slice(&job.requests), size_of_val(job.requests.as_slice()) as u64),
            (bytemuck::cast_slice(&job.dynamics), (job.dynamics.len() * 4) as u64),
            (bytemuck::cast_slice(&job.inputs), (job.inputs.len() * 4) as u64),
            (bytemuck::cast_slice(&job.sample_data), (job.samples * 4) as u64),
            (&[], (out_floats * 4) as u64),
            (bytemuck::cast_slice(&job.plan), (job.plan.len() * 4) as u64),
        ];
        for (i, (data, bytes)) in contents.iter().enumerate() {
            let buffer = pool.ensure(dev, i, *bytes, i == 0);
            if !data.is_empty() {
                queue.write_buffer(buffer, 0, data);
            }
        }
        if pool.group.is_none() {
            let pool_ref = &*pool;
            let b = |i: usize| pool_ref.buffer(i);
            let order = [b(0), b(1), &self.layout_buf, &self.weights, b(2), b(3), b(4), b(5), b(6)];
            let entries: Vec<wgpu::BindGroupEntry> = order
                .iter()
                .enumerate()
                .map(|(i, buf)| wgpu::BindGroupEntry {
                    binding: i as u32,
                    resource: if i == 0 {
                        wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: buf,
                            offset: 0,
                            size: wgpu::BufferSize::new(size_of::<Pass>() as u64),
                        })
                    } else {
                        buf.as_entire_binding()
                    },
                })
                .collect();
            let group = dev.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("plan"),
                layout: &self.plan_bgl,
                entries: &entries,
            });
            drop(entries);
            pool.group = Some(group);
        }
        let group = pool.group.as_ref().expect("made above");
        let mut commands =
            dev.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("plan") });
        {
            let mut cpass = commands.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("plan"),
                timestamp_writes: None,
            });
            for (i, (pipeline, _, groups)) in passes.iter().enumerate() {
                cpass.set_pipeline(pipeline);
                cpass.set_bind_group(0, group, &[(i * align) as u32]);
                cpass.dispatch_workgroups(groups[0], groups[1], groups[2]);
            }
        }
        let (src, floats) = if read_plan { (6, job.plan.len()) } else { (5, out_floats) };
        let bytes = (floats.max(4) * 4) as u64;
        if pool.readback.as_ref().is_none_or(|(_, size)| *size < bytes) {
            let size = bytes.next_power_of_two();
            pool.readback = Some((ctx.readback_buffer(size), size));
        }
        let staging = &pool.readback.as_ref().expect("made above").0;
        ctx.submit_and_read_via(commands, pool.buffer(src), floats, staging)
    }

    pub(super) fn rollout_groups(&self, job: &Upload, count: usize) -> [u32; 3] {
        let k = if count == 0 { job.max_k } else { count };
        [(k as u32).div_ceil(SAMPLES_PER_WORKGROUP).max(1), job.requests.len() as u32, 1]
    }

    pub(super) fn plan_device(
        &self,
        pool: &mut Pool,
        planner: DevicePlanner<'_>,
        requests: &[PlanRequest<'_>],
    ) -> Result<Vec<Plan>, EvalError> {
        let p = &*self.perception;
        let h = p.horizon;
        let mut job = Upload::default();
        let (k, rounds) = match planner {
            DevicePlanner::Mppi(c) => (c.samples, c.iterations),
            DevicePlanner::Cem(c) => (c.first_samples.max(c.samples), c.rounds),
        };
        if rounds > MAX_ROUNDS {
            return Err(EvalError::Invalid(format!(
                "the GPU evaluator runs at most {MAX_ROUNDS} iterations or rounds per plan, {rounds} asked"
            )));
        }
        for (i, r) in requests.iter().enumerate() {
            let space = ActionSpace::of(r.dynamics);
            let len = space.len();
            let check = EvalRequest::of(r, Samples::Actions(&[]), r.reward);
            let probe: Vec<f32> = space.middle();
            check_request(
                p,
                self.embedding_len(),
                &EvalRequest { samples: Samples::Actions(&probe), ..check },
            )
            .map_err(|e| match e {
                EvalError::Invalid(m) => EvalError::Invalid(format!("request {i}: {m}")),
                other => other,
            })?;
            let mut info = job.add(&check, k, len, h)?;
            for round in 0..rounds {
                let s = rng::substream(r.seed, round as u32);
                info.seeds[2 * round] = s as u32;
                info.seeds[2 * round + 1] = (s >> 32) as u32;
            }
            let slot = info.plan_off as usize;
            let start = space.warm_start(r.warm_start);
            job.plan[slot..slot + len].copy_from_slice(&start);
            match planner {
                DevicePlanner::Mppi(c) => {
                    info.noise = c.noise;
                    info.temperature = c.temperature;
                    info.smoothing = c.smoothing;
                }
                DevicePlanner::Cem(c) => {
                    info.has_warm = r.warm_start.is_some() as u32;
                    info.elites = c.elites as u32;
                    info.jitter = c.jitter;
                    job.plan[slot + len..slot + 2 * len].copy_from_slice(&space.middle());
                    job.plan[slot + 2 * len] = -f32::MAX;
                }
            }
            job.requests.push(info);
        }
        let n = job.requests.len() as u32;
        let total = job.total as u32;
        let pass = |mode: u32, round: usize, count: usize| Pass {
            mode,
            round: round as u32,
            total,
            horizon: h as u32,
            count: count as u32,
            ..Pass::default()
        };
        let mut passes = Vec::new();
        let mut evaluated = 0;
        match planner {
            DevicePlanner::Mppi(c) => {
                for it in 0..c.iterations {
                    passes.push((
                        &self.rollout,
                        pass(MODE_MPPI, it, 0),
                        self.rollout_groups(&job, 0),
                    ));
                    passes.push((&self.mppi_update, pass(MODE_MPPI, it, 0), [n, 1, 1]));
                    evaluated += c.samples;
                }
                passes.push((&self.rollout, pass(MODE_PLAN_MEAN, 0, 1), [1, n, 1]));
            }
            DevicePlanner::Cem(c) => {
                for round in 0..c.rounds {
                    let count = if round == 0 { c.first_samples } else { c.samples };
                    let mode = if round == 0 { MODE_CEM_UNIFORM } else { MODE_CEM_GAUSSIAN };
                    passes.push((
                        &self.rollout,
                        pass(mode, round, count),
                        self.rollout_groups(&job, count),
                    ));
                    passes.push((&self.cem_update, pass(mode, round, count), [n, 1, 1]));
                    evaluated += count;
                }
                passes.push((&self.rollout, pass(MODE_PLAN_BEST, 0, 1), [1, n, 1]));
            }
        }
        let slots = self.run(pool, &job, &passes, true)?;
        Ok(requests
            .iter()
            .zip(&job.requests)
            .map(|(r, info)| {
                let len = info.len as usize;
                let res = info.plan_off as usize + plan_result_offset(len);
                let actions = slots[res..res + len].to_vec();
                let pose = res + len;
                Plan {
                    first_action: actions[..r.dynamics.action_dim].to_vec(),
                    actions,
                    pose_changes: slots[pose..pose + 3 * h].to_vec(),
                    collision: slots[pose + 3 * h..pose + 4 * h].to_vec(),
                    score: slots[pose + 4 * h],
                    samples: evaluated + 1,
                }
            })
            .collect())
    }
}
