"""PGP's encoder: GRUs over the target history, the neighbour histories and the lane-node poses,
agent-to-node attention, then GAT layers over the lane graph.

Parameter names and shapes are those of the official ``PGPEncoder`` (``models/encoders/
pgp_encoder.py``), so an official ``state_dict`` loads strictly. Sizes: ``B`` samples, ``T`` history
steps (5), ``N`` lane nodes, ``P`` poses per node (20), ``V`` vehicles, ``Q`` pedestrians, ``E``
edges per node (the last one terminal).

Masks follow the official convention: in ``*_masks`` a 1 marks a *missing* entry. The agent-node
masks are **float** and are *added* to the attention logits (``nn.MultiheadAttention`` adds a
float ``attn_mask``), exactly as in the official model; they are not converted to -inf.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn.utils.rnn import pack_padded_sequence

from .config import EncoderConfig


def encode_variable_sequences(emb: Tensor, masks: Tensor, gru: nn.GRU) -> Tensor:
    """Final GRU state of every non-empty sequence of a padded set of sequences.

    Args:
        emb: ``[B,S,T,F]`` embedded sequences (valid steps first, padding after).
        masks: ``[B,S,T,*]`` with 1 on missing steps (only channel 0 is read).
        gru: a ``batch_first`` GRU.

    Returns:
        ``[B,S,H]``: the state after each sequence's last valid step; zeros for empty sequences.
    """
    B, S = emb.shape[:2]
    present = masks[..., 0] == 0                                   # [B,S,T]
    lengths = present.sum(-1)                                      # [B,S]
    nonempty = lengths > 0
    out = emb.new_zeros(B, S, gru.hidden_size)
    if not bool(nonempty.any()):
        return out
    packed = pack_padded_sequence(emb[nonempty], lengths[nonempty].cpu(), batch_first=True,
                                  enforce_sorted=False)
    _, h_n = gru(packed)                                           # [1,K,H]
    out[nonempty] = h_n.squeeze(0)
    return out


def lane_graph_adjacency(s_next: Tensor, edge_type: Tensor) -> Tensor:
    """Symmetric lane-graph adjacency with self loops, as the GAT layers use it.

    Args:
        s_next: ``[B,N,E]`` destination node of each edge (the last column is the terminal edge).
        edge_type: ``[B,N,E]`` 0 none, 1 successor, 2 proximal, 3 terminal.

    Returns:
        ``[B,N,N]`` bool: ``adj[b,i,j]`` if ``i == j`` or a non-terminal edge joins ``i`` and ``j``.
    """
    B, N, _ = s_next.shape
    real = edge_type[:, :, :-1] != 0                               # [B,N,E-1]
    dst = s_next[:, :, :-1].long()
    adj = torch.zeros(B, N, N, dtype=torch.bool, device=s_next.device)
    b_idx, src_idx, e_idx = real.nonzero(as_tuple=True)
    adj[b_idx, src_idx, dst[b_idx, src_idx, e_idx]] = True
    adj |= torch.eye(N, dtype=torch.bool, device=s_next.device)
    return adj | adj.transpose(1, 2)


class GAT(nn.Module):
    """One graph-attention layer: single-head scaled dot-product attention over graph neighbours."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.query_emb = nn.Linear(in_channels, out_channels)
        self.key_emb = nn.Linear(in_channels, out_channels)
        self.val_emb = nn.Linear(in_channels, out_channels)
        self.att = nn.MultiheadAttention(out_channels, 1)

    def forward(self, node_enc: Tensor, adj: Tensor) -> Tensor:
        """``node_enc`` ``[B,N,C]``, ``adj`` ``[B,N,N]`` bool -> ``[B,N,C]``."""
        x = node_enc.transpose(0, 1)                               # [N,B,C]
        # need_weights stays True (the default): the same attention code path as the official.
        out, _ = self.att(self.query_emb(x), self.key_emb(x), self.val_emb(x), attn_mask=~adj)
        return out.transpose(0, 1)


class PGPEncoder(nn.Module):
    def __init__(self, cfg: EncoderConfig | None = None) -> None:
        super().__init__()
        c = cfg or EncoderConfig()
        self.target_agent_emb = nn.Linear(c.target_agent_feat_size, c.target_agent_emb_size)
        self.target_agent_enc = nn.GRU(c.target_agent_emb_size, c.target_agent_enc_size,
                                       batch_first=True)
        self.node_emb = nn.Linear(c.node_feat_size, c.node_emb_size)
        self.node_encoder = nn.GRU(c.node_emb_size, c.node_enc_size, batch_first=True)
        # +1 input channel: 0 for vehicles, 1 for pedestrians.
        self.nbr_emb = nn.Linear(c.nbr_feat_size + 1, c.nbr_emb_size)
        self.nbr_enc = nn.GRU(c.nbr_emb_size, c.nbr_enc_size, batch_first=True)
        self.query_emb = nn.Linear(c.node_enc_size, c.node_enc_size)
        self.key_emb = nn.Linear(c.nbr_enc_size, c.node_enc_size)
        self.val_emb = nn.Linear(c.nbr_enc_size, c.node_enc_size)
        self.a_n_att = nn.MultiheadAttention(c.node_enc_size, num_heads=1)
        self.mix = nn.Linear(c.node_enc_size * 2, c.node_enc_size)
        self.leaky_relu = nn.LeakyReLU()
        self.gat = nn.ModuleList([GAT(c.node_enc_size, c.node_enc_size)
                                  for _ in range(c.num_gat_layers)])

    def forward(self, inputs: dict) -> dict:
        """Encode one PGP input dictionary (see :mod:`.inputs` for the layout).

        Returns the official encodings dictionary: ``target_agent_encoding`` ``[B,Ct]``,
        ``context_encoding`` with ``combined`` ``[B,N,C]`` and ``combined_masks`` ``[B,N]`` (1 on
        padded nodes), and ``init_node``, ``node_seq_gt``, ``s_next``, ``edge_type`` passed through.
        The inputs are never modified.
        """
        act = self.leaky_relu
        _, target_enc = self.target_agent_enc(act(self.target_agent_emb(
            inputs["target_agent_representation"])))
        target_enc = target_enc.squeeze(0)                         # [B,Ct]

        lanes = inputs["map_representation"]
        node_masks_full = lanes["lane_node_masks"]                 # [B,N,P,6]
        node_enc = encode_variable_sequences(act(self.node_emb(lanes["lane_node_feats"])),
                                             node_masks_full, self.node_encoder)

        agents = inputs["surrounding_agent_representation"]
        veh, ped = agents["vehicles"], agents["pedestrians"]
        veh = torch.cat((veh, torch.zeros_like(veh[..., :1])), dim=-1)
        ped = torch.cat((ped, torch.ones_like(ped[..., :1])), dim=-1)
        veh_enc = encode_variable_sequences(act(self.nbr_emb(veh)), agents["vehicle_masks"],
                                            self.nbr_enc)
        ped_enc = encode_variable_sequences(act(self.nbr_emb(ped)), agents["pedestrian_masks"],
                                            self.nbr_enc)

        nbr_enc = torch.cat((veh_enc, ped_enc), dim=1).transpose(0, 1)   # [V+Q,B,C]
        queries = self.query_emb(node_enc).transpose(0, 1)               # [N,B,C]
        a_n_masks = torch.cat((inputs["agent_node_masks"]["vehicles"],
                               inputs["agent_node_masks"]["pedestrians"]), dim=2)  # [B,N,V+Q]
        att, _ = self.a_n_att(queries, self.key_emb(nbr_enc), self.val_emb(nbr_enc),
                              attn_mask=a_n_masks)
        node_enc = act(self.mix(torch.cat((node_enc, att.transpose(0, 1)), dim=2)))

        adj = lane_graph_adjacency(lanes["s_next"], lanes["edge_type"])
        for layer in self.gat:
            node_enc = node_enc + layer(node_enc, adj)

        padded_nodes = (node_masks_full[..., 0] != 0).all(dim=2).float()  # [B,N]
        encodings = {
            "target_agent_encoding": target_enc,
            "context_encoding": {"combined": node_enc, "combined_masks": padded_nodes,
                                 "map": None, "vehicles": None, "pedestrians": None,
                                 "map_masks": None, "vehicle_masks": None,
                                 "pedestrian_masks": None},
        }
        if "init_node" in inputs:
            encodings["init_node"] = inputs["init_node"]
            encodings["node_seq_gt"] = inputs.get("node_seq_gt")
            encodings["s_next"] = lanes["s_next"]
            encodings["edge_type"] = lanes["edge_type"]
        return encodings
