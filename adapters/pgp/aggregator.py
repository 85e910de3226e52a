"""PGP's aggregator: the policy header over lane-graph edges, traversal sampling, and attention
over the nodes of each sampled traversal.

Parameter names and shapes are those of the official ``PGP`` aggregator (``models/aggregators/
pgp.py``). Sizes: ``B`` samples, ``N`` lane nodes, ``E`` edges per node (the last one is the
terminal edge to the node's goal state), ``S`` sampled traversals, ``H`` traversal horizon.

Goal states are numbered ``N..2N-1`` (node ``i``'s goal is ``N + i``); once a traversal reaches a
goal state it stays there.

Randomness: the initial node and every edge are drawn with ``torch.multinomial(p, 1, True)`` on
the row-normalised probabilities, in the same order and with the same shapes as the official
``Categorical(p).sample()`` calls, so that with the same global torch seed the traversals are the
same. Pass a ``torch.Generator`` to draw from it instead of the global generator.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import AggregatorConfig
from .posenc import SinusoidalEncoding1D


def _categorical(probs: Tensor, generator: torch.Generator | None) -> Tensor:
    """One draw per row of ``probs`` ``[R,K]`` -> ``[R]`` (what ``Categorical(probs).sample()``
    does)."""
    p = probs / probs.sum(-1, keepdim=True)
    return torch.multinomial(p, 1, True, generator=generator).squeeze(1)


class PGPAggregator(nn.Module):
    def __init__(self, cfg: AggregatorConfig | None = None) -> None:
        super().__init__()
        c = cfg or AggregatorConfig()
        self.pre_train = c.pre_train
        self.pi_h1 = nn.Linear(2 * c.node_enc_size + c.target_agent_enc_size + 2, c.pi_h1_size)
        self.pi_h2 = nn.Linear(c.pi_h1_size, c.pi_h2_size)
        self.pi_op = nn.Linear(c.pi_h2_size, 1)
        self.pi_h1_goal = nn.Linear(c.node_enc_size + c.target_agent_enc_size, c.pi_h1_size)
        self.pi_h2_goal = nn.Linear(c.pi_h1_size, c.pi_h2_size)
        self.pi_op_goal = nn.Linear(c.pi_h2_size, 1)
        self.leaky_relu = nn.LeakyReLU()
        self.log_softmax = nn.LogSoftmax(dim=2)
        self.horizon = c.horizon
        self.num_samples = c.num_samples
        self.pos_enc = SinusoidalEncoding1D(c.node_enc_size)
        self.query_emb = nn.Linear(c.target_agent_enc_size, c.emb_size)
        self.key_emb = nn.Linear(c.node_enc_size, c.emb_size)
        self.val_emb = nn.Linear(c.node_enc_size, c.emb_size)
        self.mha = nn.MultiheadAttention(c.emb_size, c.num_heads)

    # --- forward ------------------------------------------------------------------------------
    def forward(self, encodings: dict, generator: torch.Generator | None = None) -> dict:
        """Returns ``agg_encoding`` ``[B,S,Ct+emb]``, ``pi`` ``[B,N,E]`` (log-probabilities over
        each node's edges) and ``traversals`` ``[B,S,H]`` (the sampled node sequences, in the
        order of the rows of ``agg_encoding``)."""
        target_enc = encodings["target_agent_encoding"]
        node_enc = encodings["context_encoding"]["combined"]
        node_masks = encodings["context_encoding"]["combined_masks"]
        s_next, edge_type = encodings["s_next"], encodings["edge_type"]

        pi = self.compute_policy(target_enc, node_enc, node_masks, s_next, edge_type)
        if self.pre_train and self.training:
            traversals = encodings["node_seq_gt"].long().unsqueeze(1).expand(
                -1, self.num_samples, -1)
        else:
            traversals = self.sample_policy(pi.exp(), s_next, encodings["init_node"], generator)
        agg, traversals = self.aggregate(traversals, node_enc, target_enc)
        return {"agg_encoding": agg, "pi": pi, "traversals": traversals}

    # --- policy header ------------------------------------------------------------------------
    def _edge_mlp(self, x: Tensor) -> Tensor:
        act = self.leaky_relu
        return self.pi_op(act(self.pi_h2(act(self.pi_h1(x)))))

    def _goal_mlp(self, x: Tensor) -> Tensor:
        act = self.leaky_relu
        return self.pi_op_goal(act(self.pi_h2_goal(act(self.pi_h1_goal(x)))))

    def compute_policy(self, target_enc: Tensor, node_enc: Tensor, node_masks: Tensor,
                       s_next: Tensor, edge_type: Tensor) -> Tensor:
        """Log-probabilities ``[B,N,E]`` over each node's edges (``-inf`` where there is none).

        Successor/proximal edges score ``MLP(target, src, dst, one_hot(type))``; the terminal
        edge scores ``MLP_goal(target, src)``. Only existing edges (and non-padded nodes for the
        terminal edge) go through the MLPs.
        """
        B, N, E = s_next.shape
        et = edge_type[:, :, :-1]
        is_edge = (et == 1) | (et == 2)                            # [B,N,E-1]
        b, src, e = is_edge.nonzero(as_tuple=True)
        dst = s_next[:, :, :-1][b, src, e].long()
        feats = torch.cat((target_enc[b], node_enc[b, src], node_enc[b, dst],
                           (et[b, src, e] == 1).unsqueeze(1).to(node_enc.dtype),
                           (et[b, src, e] == 2).unsqueeze(1).to(node_enc.dtype)), dim=1)
        edge_logits = node_enc.new_zeros(B, N, E - 1)
        edge_logits[b, src, e] = self._edge_mlp(feats).squeeze(1)

        real = node_masks == 0                                     # [B,N]
        gb, gn = real.nonzero(as_tuple=True)
        goal_logits = node_enc.new_zeros(B, N, 1)
        goal_logits[gb, gn, 0] = self._goal_mlp(
            torch.cat((target_enc[gb], node_enc[gb, gn]), dim=1)).squeeze(1)

        logits = torch.cat((edge_logits, goal_logits), dim=-1)
        exists_bias = torch.log((edge_type != 0).to(logits.dtype))   # 0 or -inf
        return self.log_softmax(logits + exists_bias)

    # --- traversal sampling ---------------------------------------------------------------------
    @torch.no_grad()
    def sample_policy(self, pi: Tensor, s_next: Tensor, init_node: Tensor,
                      generator: torch.Generator | None = None) -> Tensor:
        """Sample ``S`` traversals of ``H`` nodes per sample.

        Args:
            pi: ``[B,N,E]`` edge probabilities.
            s_next: ``[B,N,E]`` destination of each edge (the terminal column holds ``N + i``).
            init_node: ``[B,N]`` probabilities of the first node.
        Returns:
            ``[B,S,H]`` long node indices (``>= N`` for goal states).
        """
        B, N, _ = pi.shape
        S, H = self.num_samples, self.horizon
        rows = torch.arange(B, device=pi.device).repeat_interleave(S)          # [B*S]
        # Goal states only have their (terminal) self transition.
        goal_pi = torch.zeros_like(pi)
        goal_pi[:, :, -1] = 1
        goal_next = torch.zeros_like(s_next)
        goal_next[:, :, -1] = N + torch.arange(N, device=s_next.device, dtype=s_next.dtype)
        pi_all = torch.cat((pi, goal_pi), dim=1)                               # [B,2N,E]
        next_all = torch.cat((s_next, goal_next), dim=1)

        out = torch.zeros(B, S, H, dtype=torch.long, device=pi.device)
        s = _categorical(init_node.repeat_interleave(S, dim=0), generator)     # [B*S]
        out[:, :, 0] = s.view(B, S)
        for n in range(1, H):
            a = _categorical(pi_all[rows, s], generator)
            s = next_all[rows, s, a].long()
            out[:, :, n] = s.view(B, S)
        return out

    # --- attention along traversals -----------------------------------------------------------
    def aggregate(self, traversals: Tensor, node_enc: Tensor,
                  target_enc: Tensor) -> tuple[Tensor, Tensor]:
        """Attend from the target encoding to the nodes of each traversal.

        Identical traversals share one attention computation. As in the official code, the
        output rows are ordered by traversal (lexicographically sorted per sample), so row ``j``
        of ``agg`` belongs to row ``j`` of the returned traversals, not to input row ``j``.

        Returns:
            agg ``[B,S,Ct+emb]`` and the traversals ``[B,S,H]`` in the output order.
        """
        B, N, _ = node_enc.shape
        S = traversals.shape[1]
        uniq, counts, owner = [], [], []
        for b in range(B):
            u, c = torch.unique(traversals[b], dim=0, return_counts=True)
            uniq.append(u)
            counts.append(c)
            owner.append(torch.full((u.shape[0],), b, dtype=torch.long, device=u.device))
        trav_u = torch.cat(uniq)                                               # [U,H]
        count_u = torch.cat(counts)
        owner_u = torch.cat(owner)

        with_goals = torch.cat((node_enc, torch.zeros_like(node_enc)), dim=1)   # [B,2N,C]
        nodes = with_goals[owner_u.unsqueeze(1), trav_u]                        # [U,H,C]
        nodes = nodes + self.pos_enc(nodes)
        query = self.query_emb(target_enc[owner_u]).unsqueeze(0)                # [1,U,D]
        keys = self.key_emb(nodes).transpose(0, 1)                              # [H,U,D]
        vals = self.val_emb(nodes).transpose(0, 1)
        att, _ = self.mha(query, keys, vals, key_padding_mask=trav_u >= N)
        att = att.squeeze(0).repeat_interleave(count_u, dim=0).view(B, S, -1)
        agg = torch.cat((target_enc.unsqueeze(1).expand(-1, S, -1), att), dim=-1)
        ordered = trav_u.repeat_interleave(count_u, dim=0).view(B, S, -1)
        return agg, ordered
